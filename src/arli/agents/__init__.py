"""arli.agents."""

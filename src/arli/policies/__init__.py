"""arli.policies."""

"""arli.experiments."""

"""arli.data."""

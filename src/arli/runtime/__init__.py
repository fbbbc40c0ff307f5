"""arli.runtime."""

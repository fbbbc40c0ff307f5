"""arli.envs."""

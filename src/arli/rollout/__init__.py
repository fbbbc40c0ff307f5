"""arli.rollout."""

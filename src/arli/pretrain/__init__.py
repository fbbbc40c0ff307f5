"""arli.pretrain."""

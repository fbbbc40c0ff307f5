"""Stand-in for wandb (benchmarks/gpu/stubs/_arli_stub.py)."""
from _arli_stub import install

install(__name__, globals())

"""Stand-in for omegaconf (benchmarks/gpu/stubs/_arli_stub.py)."""
from _arli_stub import install

install(__name__, globals())

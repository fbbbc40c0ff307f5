"""Stand-ins for packages that kinetix-env (and gymnax) import at module level but arli's GPU jobs
never call: wandb (kinetix.util.config/saving), seaborn (gymnax's pong), grain and zarr
(kinetix.data.data_utils), omegaconf (kinetix.util.config). benchmarks/gpu/run_*.sh copies a stub into the install folder only
when the real package is not importable there, so that their ~60 MiB of wheels need not be
carried to the offline GPU machine. Any use beyond the import raises, naming the package."""

from __future__ import annotations

import sys
import types


def install(name: str, namespace: dict, submodules: tuple[str, ...] = ()) -> None:
    def missing(*_a, **_k):
        raise ImportError(f"{name} is a stand-in on this machine (benchmarks/gpu/stubs): install the real package to use it")

    class Missing:
        """Any attribute of the stand-in: usable as a base class or an annotation; calling it raises."""

        def __init__(self, *a, **k):
            missing()

        def __init_subclass__(cls, **kw):
            pass

    def getattr_(attr: str):
        if attr.startswith("__") and attr.endswith("__"):
            raise AttributeError(attr)
        return Missing

    namespace["__getattr__"] = getattr_
    namespace["__arli_stub__"] = True
    namespace["__version__"] = "0+arli.stub"
    for sub in submodules:
        mod = types.ModuleType(f"{name}.{sub}", f"stand-in for {name}.{sub}")
        mod.__getattr__ = getattr_
        mod.__arli_stub__ = True
        sys.modules[mod.__name__] = mod
        namespace[sub] = mod

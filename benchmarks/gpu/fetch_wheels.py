"""Download the py3.12 wheels a bare GPU machine lacks for arli's GPU jobs (no network there).

    nice -n 10 taskset -c 0 .venv/bin/python benchmarks/gpu/fetch_wheels.py          # -> benchmarks/gpu/wheels/
    .venv/bin/python benchmarks/gpu/fetch_wheels.py --report                          # the closure, sizes, reasons

The GPU image brings its own CUDA JAX 0.11.x with flax / optax / chex / orbax. This script walks
the dependency closure of arli's pinned dependencies (pyproject.toml `[project] dependencies`) by
reading each wheel's METADATA (Requires-Dist, markers evaluated for CPython 3.12 on
linux x86_64), one `pip download --no-deps` per package:

- the image's packages (IMAGE_ROOTS) and everything in *their* metadata closure are left out: the
  image has them (their wheels are read from a cache outside the repository, never carried);
- EXCLUDE names packages in the closure that arli's GPU jobs never import (traced with
  `benchmarks/gpu/trace_imports.py` under the project's .venv: `arli finetune`/`compare` on a
  Kinetix level and `arli pretrain`), each with its reason, to keep the carried files within the
  device tool's 64 MiB (minus the repository);
- OVERRIDES replaces a version a dependency pins where that one fails under JAX 0.11 (jax2d);
- a pinned package takes its pin; any other the version installed in the running interpreter's
  environment (the project's .venv, where arli's tests pass) when it satisfies the requirement,
  else the newest release that does.

Writes benchmarks/gpu/wheels/*.whl (ignored by git) and benchmarks/gpu/wheels/MANIFEST.json (what
was taken, why each package is there, its size; what was left out and why).
"""

from __future__ import annotations

import argparse
import email.parser
import importlib.metadata as md
import json
import os
import re
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

try:
    from packaging.markers import Marker
    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name
    from packaging.version import Version
except ImportError:  # pip vendors it
    from pip._vendor.packaging.markers import Marker
    from pip._vendor.packaging.requirements import Requirement
    from pip._vendor.packaging.utils import canonicalize_name
    from pip._vendor.packaging.version import Version

ROOT = Path(__file__).resolve().parents[2]
WHEELS = ROOT / "benchmarks" / "gpu" / "wheels"
CACHE = Path(os.environ.get("ARLI_WHEEL_CACHE", Path.home() / ".cache" / "arli-gpu-wheels"))
PLATFORMS = ["manylinux2014_x86_64", "manylinux_2_17_x86_64", "manylinux_2_28_x86_64"]
IMAGE_PLATFORMS = PLATFORMS + ["manylinux_2_27_x86_64"]  # jaxlib 0.11's wheels are manylinux_2_27
ENV = {"python_version": "3.12", "python_full_version": "3.12.3", "implementation_name": "cpython",
       "platform_python_implementation": "CPython", "sys_platform": "linux", "platform_system": "Linux",
       "platform_machine": "x86_64", "os_name": "posix"}

# What the GPU image brings (its CUDA JAX and the libraries installed with it), at the versions of
# the JAX 0.11 line; their metadata closure is the image's too.
IMAGE_ROOTS = ["jax==0.11.2", "jaxlib==0.11.2", "flax==0.12.12", "optax==0.2.9", "chex==0.1.92",
               "orbax-checkpoint==0.12.13"]

# In the closure of arli's dependencies, never imported by the GPU jobs (trace_imports.py); the reason.
EXCLUDE = {
    "argparse": "a Python 2 backport kinetix-env lists; on PYTHONPATH it would shadow the stdlib's argparse",
    "pygame": "kinetix-env's interactive editor/viewer; not imported (arli renders with jaxgl); 13 MiB",
    "pygame-widgets": "the same editor's widgets; not imported",
    "moviepy": "kinetix-env's video writing; not imported (1.0.3 has no wheel, only an sdist)",
    "hydra-core": ("kinetix-env's training scripts' config system; not imported (arli uses tyro); its omegaconf is "
                   "imported by kinetix.util.config but never called: stubbed (omegaconf's antlr4 4.9.3 has no wheel)"),
    # imported at module level, never called on arli's paths: stand-ins in benchmarks/gpu/stubs/
    "wandb": "kinetix.util.config/saving import it for kinetix's own training logs; stubbed (20 MiB + its deps)",
    "seaborn": "gymnax's pong env imports it for a colour palette; stubbed (pulls pandas, 11 MiB)",
    "grain": "kinetix.data.data_utils (kinetix's BC data loader) imports it; stubbed (pulls array_record, 10 MiB)",
    "zarr": "the same data loader; stubbed",
    "numcodecs": "zarr's codecs (kinetix-env pins it); only imported through zarr (8 MiB)",
}
# Versions taken instead of the pinned one (kinetix-env's Requires-Dist), with the reason.
OVERRIDES = {
    "jax2d": ("1.0.2", "kinetix-env 3.0.2 pins jax2d==1.0.1, whose engine.py/collision.py call jnp.clip(a_min=, a_max=), "
                       "keywords JAX 0.11 removed (TypeError); 1.0.2 differs from 1.0.1 only in passing min=/max= "
                       "(accepted since JAX 0.4.27, so the same physics under 0.9 and 0.11)"),
}
STUBS = ("wandb", "seaborn", "grain", "zarr", "omegaconf")
"""EXCLUDE entries that run_*.sh replaces by benchmarks/gpu/stubs/<name> when the image lacks them."""

_pip_lock = None


def pip_download(spec: str, dest: Path, platforms: list[str]) -> Path:
    """One wheel, no dependencies, for CPython 3.12 manylinux x86_64 (pure-python wheels too)."""
    dest.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--disable-pip-version-check",
           "--python-version", "3.12", *[a for p in platforms for a in ("--platform", p)],
           "--only-binary=:all:", "--no-deps", "--dest", str(dest), spec]
    before = set(dest.glob("*.whl"))
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"pip download {spec} failed:\n{out.stderr[-2000:]}")
    name = canonicalize_name(Requirement(spec).name)
    new = set(dest.glob("*.whl")) - before
    cands = new or {w for w in dest.glob("*.whl") if canonicalize_name(w.name.split("-")[0]) == name}
    pin = str(Requirement(spec).specifier).removeprefix("==")
    cands = [w for w in cands if canonicalize_name(w.name.split("-")[0]) == name and (not pin or w.name.split("-")[1] == pin or new)]
    if not cands:
        raise SystemExit(f"pip download {spec}: no wheel found in {dest}")
    return sorted(cands)[-1]


def wheel_meta(path: Path) -> tuple[str, str, list[str]]:
    with zipfile.ZipFile(path) as z:
        name = next(n for n in z.namelist() if re.fullmatch(r"[^/]+\.dist-info/METADATA", n))
        msg = email.parser.Parser().parsestr(z.read(name).decode())
    return msg["Name"], msg["Version"], msg.get_all("Requires-Dist") or []


def requirements(reqs: list[str], extras: set[str]) -> list[Requirement]:
    out = []
    for r in map(Requirement, reqs):
        if r.marker is None or any(r.marker.evaluate(ENV | {"extra": e}) for e in (extras or {""})):
            out.append(r)
    return out


def choose(req: Requirement, pins: dict[str, str]) -> str:
    """The spec to download for a requirement: the pin, the installed version, or the newest match."""
    name = canonicalize_name(req.name)
    if name in OVERRIDES:
        return f"{req.name}=={OVERRIDES[name][0]}"
    if name in pins:
        return f"{req.name}=={pins[name]}"
    try:
        have = md.version(req.name)
        if req.specifier.contains(Version(have), prereleases=True):
            return f"{req.name}=={have}"
    except md.PackageNotFoundError:
        pass
    return f"{req.name}{req.specifier}"


def walk(roots: list[str], dest: Path, platforms: list[str], pins: dict[str, str], stop: set[str],
         log: bool) -> dict[str, dict]:
    """BFS over Requires-Dist from `roots`; packages in `stop` are recorded but not entered."""
    seen: dict[str, dict] = {}
    queue = [(Requirement(r), "root") for r in roots]
    while queue:
        req, parent = queue.pop(0)
        name = canonicalize_name(req.name)
        if name in seen:
            seen[name]["required_by"].append(f"{parent}: {req}")
            seen[name]["extras"] |= set(req.extras)
            if set(req.extras) - seen[name].get("entered_extras", set()) and "wheel" in seen[name]:
                _, _, reqs = wheel_meta(Path(seen[name]["wheel"]))
                for sub in requirements(reqs, set(req.extras)):
                    if sub.marker is not None:
                        queue.append((sub, name))
                seen[name]["entered_extras"] |= set(req.extras)
            continue
        seen[name] = {"required_by": [f"{parent}: {req}"], "extras": set(req.extras)}
        if name in stop:
            continue
        spec = choose(req, pins) if parent != "root" else str(req)
        whl = pip_download(spec, dest, platforms)
        dist, version, reqs = wheel_meta(whl)
        seen[name] |= {"wheel": str(whl), "version": version, "bytes": whl.stat().st_size,
                       "entered_extras": set(req.extras)}
        if log:
            print(f"  {whl.name:70s} {whl.stat().st_size / 2**20:7.2f} MiB  <- {parent}", flush=True)
        for sub in requirements(reqs, set(req.extras)):
            queue.append((sub, name))
    return seen


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--report", action="store_true", help="print the closure and sizes; keep the wheels folder as it is")
    p.add_argument("--limit-mib", type=float, default=64.0, help="the device tool's carry limit (repository included)")
    p.add_argument("--no-exclude", action="store_true", help="(with --report) the whole closure, EXCLUDE ignored")
    args = p.parse_args()
    excluded = {} if args.no_exclude else EXCLUDE
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    pins = {canonicalize_name(Requirement(d).name): str(Requirement(d).specifier).removeprefix("==") for d in deps}
    image_names = {canonicalize_name(Requirement(r).name) for r in IMAGE_ROOTS}

    print("[1/2] the image's closure (read from cached wheels, not carried):", CACHE)
    image = walk(IMAGE_ROOTS, CACHE, IMAGE_PLATFORMS, {}, set(), log=True)
    provided = set(image)
    print(f"      {len(provided)} packages: {', '.join(sorted(provided))}")

    print("[2/2] arli's closure (pyproject.toml dependencies):")
    stage = CACHE / "arli"
    stop = provided | {canonicalize_name(n) for n in excluded}
    ours = walk([choose(Requirement(d), pins) for d in deps if canonicalize_name(Requirement(d).name) not in image_names],
                stage, PLATFORMS, pins, stop, log=True)
    take = {n: r for n, r in ours.items() if n not in stop}
    left = {n: ("in the image" if n in provided else excluded.get(n, "?")) for n in ours if n in stop}
    total = sum(r["bytes"] for r in take.values())
    tracked = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                             capture_output=True).stdout.decode().split("\0")
    repo = sum((ROOT / f).stat().st_size for f in tracked if f and (ROOT / f).is_file())
    print(f"\ntaking {len(take)} wheels, {total / 2**20:.2f} MiB; the repository's carried files {repo / 2**20:.2f} MiB; "
          f"together {(total + repo) / 2**20:.2f} of {args.limit_mib:g} MiB")
    for n, why in sorted(left.items()):
        print(f"  left out {n}: {why}")
    if total + repo > args.limit_mib * 2**20 and not args.report:
        raise SystemExit("over the carry limit: add packages the jobs never import to EXCLUDE")
    if args.report:
        return
    WHEELS.mkdir(parents=True, exist_ok=True)
    for old in WHEELS.glob("*.whl"):
        old.unlink()
    for r in take.values():
        src = Path(r["wheel"])
        (WHEELS / src.name).write_bytes(src.read_bytes())
    manifest = {
        "command": "python " + " ".join(sys.argv), "python": "3.12", "platforms": PLATFORMS,
        "image_roots": IMAGE_ROOTS, "overrides": OVERRIDES, "image_closure": sorted(provided),
        "wheels": {n: {"file": Path(r["wheel"]).name, "version": r["version"], "bytes": r["bytes"],
                       "required_by": r["required_by"]} for n, r in sorted(take.items())},
        "left_out": {n: {"why": why, "required_by": ours[n]["required_by"]} for n, why in sorted(left.items())},
        "total_bytes": total, "repo_bytes": repo,
    }
    (WHEELS / "MANIFEST.json").write_text(json.dumps(manifest, indent=1, default=sorted) + "\n")
    print(f"wrote {len(take)} wheels and MANIFEST.json to {WHEELS}")


if __name__ == "__main__":
    main()

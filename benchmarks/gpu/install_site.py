"""Install the carried wheels into a target folder for the offline GPU machine (run_*.sh source it
through setup_site.sh). Wheels of distributions the interpreter already has (the image's) are
skipped unless --all; then the stand-ins of benchmarks/gpu/stubs/ are copied in for the packages
that are still not importable; prints the versions arli will run with and JAX's devices.

    python3 benchmarks/gpu/install_site.py --site /tmp/arli_gpu_site [--wheels benchmarks/gpu/wheels] [--all]
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.metadata as md
import importlib.util
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
STUBS = ("wandb", "seaborn", "grain", "zarr", "omegaconf")


def norm(name: str) -> str:
    return name.lower().replace("-", "_").replace(".", "_")


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--site", required=True)
    p.add_argument("--wheels", default=str(HERE / "wheels"))
    p.add_argument("--all", action="store_true", help="install every wheel, also those the interpreter has")
    a = p.parse_args()
    site = Path(a.site)
    wheels = sorted(Path(a.wheels).glob("*.whl"))
    if not wheels:
        raise SystemExit(f"no wheels in {a.wheels}: run benchmarks/gpu/fetch_wheels.py and carry the folder")
    have = {norm(d.metadata["Name"]): d.version for d in md.distributions() if d.metadata["Name"]
            and not str(getattr(d, "_path", "")).startswith(str(site))}
    todo, skipped = [], []
    for w in wheels:
        name = norm(w.name.split("-")[0])
        (skipped.append(f"{name} {have[name]}") if name in have and not a.all else todo.append(w))
    stamp = hashlib.sha256("\n".join(w.name for w in todo).encode()).hexdigest()[:16]
    marker = site / ".arli_site"
    if marker.exists() and marker.read_text().strip() == stamp:
        print(f"site {site}: already installed ({len(todo)} wheels)")
    else:
        if site.exists():
            shutil.rmtree(site)
        site.mkdir(parents=True)
        pip = subprocess.run([sys.executable, "-m", "pip", "--version"], capture_output=True).returncode == 0
        if pip and todo:
            subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-index", "--no-deps",
                            "--disable-pip-version-check", "--no-compile", "--target", str(site), *map(str, todo)],
                           check=True)
        else:  # no pip in the image: a wheel is a zip of its site-packages files
            for w in todo:
                zipfile.ZipFile(w).extractall(site)
        marker.write_text(stamp + "\n")
        print(f"site {site}: installed {len(todo)} wheels with {'pip' if pip else 'unzip'}")
    if skipped:
        print(f"  the interpreter already has (wheel skipped): {', '.join(skipped)}")
    sys.path.insert(0, str(site))
    importlib.invalidate_caches()
    stubbed = []
    for name in STUBS:
        if (site / name).exists() and (site / name / ".arli_stub").exists():
            stubbed.append(name)
        elif importlib.util.find_spec(name) is None:
            shutil.copytree(HERE / "stubs" / name, site / name)
            (site / name / ".arli_stub").touch()
            stubbed.append(name)
    if stubbed:
        shutil.copyfile(HERE / "stubs" / "_arli_stub.py", site / "_arli_stub.py")
        print(f"  stand-ins (imported by kinetix-env/gymnax, never called by arli): {', '.join(stubbed)}")


if __name__ == "__main__":
    main()

"""Tasks by name and the base policies shipped for them."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from arli.config import ConfigError
from arli.envs.base import Env


def make_env(name: str, action_noise: float = 0.0, dense_reward: bool = False) -> Env:
    """`toy`, `kinetix/<level name or level JSON path>` or `aloha/transfer_cube` (MuJoCo, the
    `aloha` extra; host-side, driven by the runtime's engine); `host/<name>` runs a pure-JAX one
    on the host engine too (`arli.envs.base.HostEnv`). `action_noise` is the std of Gaussian noise
    a Kinetix level adds to every action (the RTC benchmark's 0.1); `dense_reward` adds a Kinetix
    level's distance shaping to its reward (success stays the sparse goal)."""
    if name.startswith("host/"):
        from arli.envs.base import HostEnv, is_host

        inner = make_env(name.removeprefix("host/"), action_noise, dense_reward)
        return inner if is_host(inner) else HostEnv(inner)
    if action_noise and not name.startswith("kinetix/"):
        raise ConfigError(f"env_action_noise applies to Kinetix levels, not to {name!r}; leave it at 0")
    if dense_reward and not name.startswith("kinetix/"):
        raise ConfigError(f"env_dense_reward applies to Kinetix levels, not to {name!r}; leave it off")
    if name == "toy":
        from arli.envs.toy import ToyEnv

        return ToyEnv()
    if name.startswith("kinetix/"):
        from arli.envs.kinetix import KinetixConfig, make_kinetix

        return make_kinetix(KinetixConfig(level=name.removeprefix("kinetix/"), action_noise=action_noise,
                                         dense_reward=dense_reward))
    if name == "aloha/transfer_cube":
        try:
            from arli.envs.aloha import AlohaConfig, make_aloha
        except ImportError as err:
            raise ConfigError(f"{name} needs the aloha extra: pip install -e '.[aloha]' ({err})") from err
        return make_aloha(AlohaConfig())
    raise ConfigError(f"unknown env {name!r}; use 'toy', 'kinetix/<level>' (e.g. kinetix/l/mjc_swimmer) or 'aloha/transfer_cube'")


def task_env(task: str) -> str:
    """The env name of a benchmark task: a Kinetix level (`l/mjc_swimmer`) gets its `kinetix/`
    prefix; any other registered name (`aloha/transfer_cube`, `toy`, `host/...`) is kept."""
    return task if task == "toy" or task.startswith(("kinetix/", "aloha/", "host/")) else f"kinetix/{task}"


def shipped_policy_name(env_name: str) -> str:
    """File name of the base policy shipped for an env."""
    return env_name.replace("kinetix/", "kinetix_").replace("aloha/", "aloha_").replace("/", "_").replace(".json", "") + ".msgpack"


def base_policy_path(env_name: str, override: str | None = None) -> Path:
    """The base policy to load: `override` if given, else the one shipped in `arli/assets/policies`."""
    if override is not None:
        return Path(override)
    env_name = env_name.removeprefix("host/")
    path = Path(str(resources.files("arli") / "assets" / "policies" / shipped_policy_name(env_name)))
    if not path.exists():
        build = f"arli pretrain {env_name}" if env_name.startswith("kinetix/") else f"arli train-base --env {env_name}"
        raise FileNotFoundError(
            f"no base policy shipped for env {env_name!r} (looked for {path}); train one with "
            f"`{build}` and pass it with --base-policy"
        )
    return path

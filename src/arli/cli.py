"""`arli` command line: train-base, finetune, eval, plot, compare, demo (tyro)."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Annotated, Literal

import tyro

from arli.config import ConfigError
from arli.presets import FinetuneConfig
from arli.pretrain.kinetix import PretrainConfig
from arli.runtime.cli import Online, RobotArgs, Serve, online, robot, serve


@dataclasses.dataclass(frozen=True)
class TrainBase:
    """Train a base flow policy by behaviour cloning on expert demonstrations."""

    env: str = "toy"
    """Task: `toy` (expert demonstrations generated here) or `aloha/transfer_cube` (an image flow
    policy from the scripted demonstrations in `--demos`); Kinetix levels: see `arli pretrain`."""
    out: str = "runs/base/toy.msgpack"
    """Where to write the policy file."""
    seed: int = 0
    """Seed of demonstrations, initialisation and shuffling."""
    epochs: int | None = None
    """BC epochs (default: the task's recipe, toy 20, aloha/transfer_cube 60)."""
    demos: str = "runs/aloha/demos_scripted"
    """aloha/transfer_cube: the LeRobotDataset folder of `benchmarks/aloha_demos.py`."""
    num_envs: int = 256
    """Parallel demonstration episodes."""
    episodes: int = 8
    """Demonstration episodes per environment."""


@dataclasses.dataclass(frozen=True)
class Finetune:
    """Finetune a frozen base policy online with noise-space SAC under simulated latency."""

    preset: str = "cpu_toy"
    """Named preset (paper_kinetix, cpu_toy, debug_toy); fields below override it."""
    run_dir: str | None = None
    """Run directory (default runs/<preset>/<method>)."""
    resume: bool = False
    """Continue the run in run_dir from its last checkpoint (replay buffer included)."""


@dataclasses.dataclass(frozen=True)
class Eval:
    """Evaluate a run's trained pi_rl (mean noise) and the base policy on fresh episodes."""

    run_dir: str
    """A finetuning run directory."""
    episodes: int = 256
    """Evaluation episodes per seed."""
    reproduce: bool = False
    """Re-run the run's own last evaluation (its keys and episode count, `--episodes` ignored) from
    the checkpoint: the numbers must equal the last row of metrics.jsonl."""
    video: str | None = None
    """Also write a GIF of evaluation episodes of the trained pi_rl here (and of the base policy
    beside it, `<name>_base.gif`), played by the host engine under the run's latency."""
    video_episodes: int = 2
    """Episodes in each video."""


@dataclasses.dataclass(frozen=True)
class Plot:
    """Plot success curves of run directories (metrics.jsonl) into one figure."""

    run_dirs: tuple[str, ...]
    """Run directories to plot."""
    out: str = "runs/plot.png"
    """Output PNG."""


@dataclasses.dataclass(frozen=True)
class Compare:
    """Finetune several methods on one preset and print/write a comparison."""

    preset: str = "cpu_toy"
    """Named preset; fields below override it."""
    methods: tuple[str, ...] = ("dsrl", "arli")
    """Methods to compare."""
    out_dir: str = "runs/compare"
    """Where runs, summary.json and summary.png go."""
    delays: bool = False
    """Also measure the base policy's success at d = 0..e."""
    workers: int = 2
    """Jobs (groups of methods) trained in parallel local processes."""
    batch_methods: bool | None = None
    """Train methods of equal shapes (dsrl with dsrl_rtc, arli with arli_rtc) as one program
    (default: on an accelerator yes, on a CPU no, where one program per method per core is faster)."""
    ray_address: str | None = None
    """Run the methods as tasks on a Ray cluster ("auto", "ray://host:port", "local")."""


@dataclasses.dataclass(frozen=True)
class FinetuneArgs(Finetune):
    config: Annotated[FinetuneConfig, tyro.conf.arg(name="")] = FinetuneConfig()
    """The run configuration (defaults come from --preset)."""


@dataclasses.dataclass(frozen=True)
class CompareArgs(Compare):
    config: Annotated[FinetuneConfig, tyro.conf.arg(name="")] = FinetuneConfig()
    """The run configuration (defaults come from --preset)."""


def _preset_name(default: str, args: list[str]) -> str:
    """The value of --preset in `args` (first pass of a two-pass parse), else `default`."""
    preset = default
    for i, a in enumerate(args):
        if a == "--preset" and i + 1 < len(args):
            preset = args[i + 1]
        elif a.startswith("--preset="):
            preset = a.split("=", 1)[1]
    return preset


def _preset_cli(preset_default: str, args: list[str]):
    """Two-pass parse: find --preset, then let tyro override that preset's fields."""
    from arli import presets

    return presets.get_preset(_preset_name(preset_default, args))


def _finetune(args: list[str]) -> None:
    from arli import train

    base = _preset_cli("cpu_toy", args)
    a = tyro.cli(FinetuneArgs, args=args, default=FinetuneArgs(config=base), prog="arli finetune",
                 description=Finetune.__doc__)
    run_dir = a.run_dir or f"runs/{a.preset}/{a.config.method}"
    s = train.finetune(a.config, run_dir, resume=a.resume)
    print(json.dumps({k: s[k] for k in ("method", "env_steps", "base_success", "final_success")}))
    print(f"run directory: {run_dir}")


def _compare(args: list[str]) -> None:
    from arli.experiments import compare

    base = _preset_cli("cpu_toy", args)
    a = tyro.cli(CompareArgs, args=args, default=CompareArgs(config=base), prog="arli compare",
                 description=Compare.__doc__)
    out = Path(a.out_dir)
    results = compare.run_methods(a.config, a.methods, out, workers=a.workers, ray_address=a.ray_address,
                                  batch_methods=a.batch_methods)
    by_delay = compare.base_success_by_delay(a.config, range(a.config.timing.e + 1), 1024) if a.delays else None
    summary = compare.summarise(a.config.env, a.config, results, by_delay)
    compare.write_summary(summary, out, a.config.env)
    print(compare.table(summary))
    print(f"wrote {out / 'summary.json'} and {out / 'summary.png'}")


def _train_base(a: TrainBase) -> None:
    from arli.policies import flow

    epochs = {} if a.epochs is None else {"epochs": a.epochs}  # None: the task's own default
    if a.env == "aloha/transfer_cube":
        from arli.pretrain import aloha

        if not Path(a.demos, "meta", "info.json").exists():
            raise ConfigError(f"no demonstrations in {a.demos}; collect them with `python benchmarks/aloha_demos.py --root {a.demos}`")
        policy, meta = aloha.train_base(a.demos, aloha.AlohaBCConfig(seed=a.seed, **epochs))
        flow.save_policy(a.out, policy, meta)
        print(f"wrote {a.out}: {meta['demo_samples']} BC samples from {meta['demo_episodes']} episodes, "
              f"final BC loss {meta['bc_loss'][-1]:.4f}")
        return
    if a.env != "toy":
        raise ConfigError(f"train-base builds the toy and Aloha base policies; for {a.env!r} use `arli pretrain {a.env}`")
    from arli.pretrain.toy import train_toy_base

    policy, meta = train_toy_base(seed=a.seed, num_envs=a.num_envs, episodes=a.episodes, **epochs)
    flow.save_policy(a.out, policy, meta)
    print(f"wrote {a.out}: {meta['demo_samples']} BC samples, final BC loss {meta['bc_loss'][-1]:.4f}")


def _eval(a: Eval) -> None:
    from arli import train

    print(json.dumps(train.evaluate_run(a.run_dir, a.episodes, reproduce=a.reproduce), indent=2))
    if a.video:
        from arli import video

        print(json.dumps(video.run_videos(a.run_dir, a.video, a.video_episodes), indent=2))


@dataclasses.dataclass(frozen=True)
class Analyze:
    """Replay held-out episodes through every kept checkpoint: how pi_rl's noise distribution moved."""

    run_dir: str
    """A finetuning run directory trained with --keep-checkpoints."""
    seed_index: int = 0
    """Which of the run's seeds."""
    per_kind: int = 2
    """Held-out successes and failures to replay (each)."""
    max_episodes: int = 64
    """Held-out episodes to roll out at most while looking for them."""
    out_dir: str | None = None
    """Where analysis.json and the PNGs go (default <run_dir>/analysis)."""


def _analyze(a: Analyze) -> None:
    from arli import analysis

    r = analysis.analyze(a.run_dir, a.seed_index, a.per_kind, a.max_episodes, a.out_dir,
                         command="arli " + " ".join(sys.argv[1:]))
    for e in r["episodes"]:
        print(f"episode {e['episode']} ({'success' if e['success'] else 'failure'}, {e['steps']} inference steps): "
              f"effective dimensions {e['effective_dimensions']:.1f} of {r['latent_dimensions']}, "
              f"top-3 share {100 * e['top3_share']:.1f}%")
    print(f"wrote {a.out_dir or Path(a.run_dir) / 'analysis'}")


def _plot(a: Plot) -> None:
    from arli.experiments import plots

    plots.plot_runs([Path(d) for d in a.run_dirs], Path(a.out))
    print(f"wrote {a.out}")


@dataclasses.dataclass(frozen=True)
class DemoTask:
    """What `arli demo` runs for one task."""

    preset: str
    methods: tuple[str, ...]
    env_steps: int
    eval_every: int
    overrides: tuple[str, ...] = ()


DEMO_TASKS = {
    # The paper's central comparison, without RTC: naive asynchronous DSRL on the stale s_{t-d}
    # against ARLI's full state (the stale state, the committed actions, the fresher s_{t-d_rl}).
    # On a CPU the two methods train in two processes, one core each.
    # toy: the catching task built so that events during inference matter; its shipped base keeps
    # signal at d = 4 and the two methods separate within 20k env steps (results/toy/).
    "toy": DemoTask("cpu_toy", ("dsrl", "arli"), 20_000, 4_000),
    # kinetix: the shipped mjc_swimmer policy, preset cpu_kinetix (the env's action noise 0.1, so
    # success is a rate per seed); evaluations use pi_rl's mean noise only (the preset's
    # sampled-noise evaluation would double them). At 6k env steps the two have not yet separated.
    "kinetix": DemoTask("cpu_kinetix", ("dsrl", "arli"), 6_000, 1_500, ("--no-eval-sampled",)),
}


@dataclasses.dataclass(frozen=True)
class Demo:
    """The embedded default: ARLI vs naive async DSRL (no RTC) at d = 4 on the toy task (or on kinetix/l/mjc_swimmer)."""

    task: Literal["toy", "kinetix"] = "toy"
    """`toy`: the shipped toy base policy, preset cpu_toy; `kinetix`: the shipped mjc_swimmer base
    policy, preset cpu_kinetix (the env's action noise 0.1)."""
    out_dir: str | None = None
    """Where runs, summary.json and summary.png go (default runs/demo/<task>)."""
    env_steps: int | None = None
    """Environment steps per seed (default: the task's DEMO_TASKS entry)."""
    seeds: tuple[int, ...] | None = None
    """Seeds, batched into one program (default: the preset's)."""


def _demo(a: Demo) -> None:
    from arli import presets

    task = DEMO_TASKS[a.task]
    cfg = presets.get_preset(task.preset)
    steps = a.env_steps or task.env_steps
    seeds = a.seeds or cfg.seeds
    out = a.out_dir or f"runs/demo/{a.task}"
    print(f"arli demo: finetuning the shipped {cfg.env} base policy at d={cfg.timing.d}, d_rl={cfg.timing.d_rl} "
          f"with {' and '.join(task.methods)}, {len(seeds)} seeds, {steps} env steps each (preset {task.preset})")
    _compare(["--preset", task.preset, "--methods", *task.methods, "--out-dir", out, "--env-steps", str(steps),
              "--eval-every", str(task.eval_every), "--seeds", *map(str, seeds), *task.overrides])


@dataclasses.dataclass(frozen=True)
class PretrainArgs:
    """Build a Kinetix base policy: PPO expert -> demonstrations -> BC -> success at d = 0..4."""

    preset: str = "cpu"
    """Pipeline preset: cpu (about an hour on 2 cores) or rtc (the RTC pipeline's budgets, a GPU
    preset); fields below override it."""
    config: Annotated[PretrainConfig, tyro.conf.arg(name="")] = PretrainConfig()
    """Pipeline settings (defaults come from --preset)."""
    ship: bool = False
    """Copy the policy and its model card into the package's shipped assets."""
    delay_episodes: int = 512
    """Episodes per delay and execution mode for the model card."""
    recipe: Literal["given", "auto"] = "given"
    """given: the expert recipe the flags set; auto: the recipes of the decision table in turn
    (plain, dense scale 1.0, start states from random shooting), each in its own stage folder,
    until the expert solves episodes."""


def _pretrain_args(args: list[str]) -> PretrainArgs:
    """`arli pretrain [kinetix/<level>] [--preset P] [overrides]` parsed, the level folded into the config."""
    from arli.pretrain import kinetix

    env = None
    if args and not args[0].startswith("-"):
        env, args = args[0], args[1:]
        if not env.startswith("kinetix/"):
            raise ConfigError(f"pretrain builds Kinetix base policies (kinetix/<level>); got {env!r}. For the toy task use train-base")
    base = kinetix.get_preset(_preset_name("cpu", args))
    a = tyro.cli(PretrainArgs, args=args, default=PretrainArgs(config=base), prog="arli pretrain",
                 description=PretrainArgs.__doc__)
    return a if env is None else dataclasses.replace(a, config=dataclasses.replace(a.config, level=env.removeprefix("kinetix/")))


def _pretrain(args: list[str]) -> None:
    from arli.pretrain.kinetix import finish

    a = _pretrain_args(args)
    finish(a.config, ship=a.ship, delay_episodes=a.delay_episodes, auto=a.recipe == "auto")


COMMANDS = {
    "demo": (Demo, _demo),
    "pretrain": (PretrainArgs, None),
    "train-base": (TrainBase, _train_base),
    "finetune": (Finetune, None),
    "compare": (Compare, None),
    "eval": (Eval, _eval),
    "plot": (Plot, _plot),
    "analyze": (Analyze, _analyze),
    "serve": (Serve, serve),
    "robot": (RobotArgs, robot),
    "online": (Online, online),
}


def main(argv: list[str] | None = None) -> None:
    """Entry point of the `arli` console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        names = ", ".join(COMMANDS)
        msg = f"usage: arli {{{names}}} [--help]"
        if argv and argv[0] not in ("-h", "--help"):
            print(f"unknown command {argv[0]!r}\n{msg}", file=sys.stderr)
            sys.exit(2)
        print(msg)
        for name, (cls, _) in COMMANDS.items():
            print(f"  {name:<12} {cls.__doc__}")
        return
    name, rest = argv[0], argv[1:]
    try:
        if name == "finetune":
            _finetune(rest)
        elif name == "compare":
            _compare(rest)
        elif name == "pretrain":
            _pretrain(rest)
        else:
            cls, fn = COMMANDS[name]
            fn(tyro.cli(cls, args=rest, prog=f"arli {name}", description=cls.__doc__))
    except (ConfigError, FileNotFoundError, ValueError, ConnectionError) as err:
        print(f"arli {name}: error: {err}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        sys.exit(130)


if __name__ == "__main__":
    main()

"""Kinetix finetuning experiment (paper section 4.1): methods x seeds per task -> results/kinetix/finetune/.
A task is a Kinetix level (`l/mjc_swimmer`) or another env name (`aloha/transfer_cube` with
`--preset cpu_aloha` or `paper_aloha`, whose summary has the same schema).

    python benchmarks/kinetix_finetune.py [--preset cpu_kinetix] [--tasks l/mjc_swimmer ...] [--methods ...]
                                 [--env-steps N] [--eval-every N] [--seeds 0 1 2] [--workers 2]
                                 [--ray-address auto]

d = 4, d_rl = 1, e = 4, H = 8; evaluation over the preset's eval_episodes (50, as the paper) with
pi_rl's mean noise; `train_success_per_seed` is the success rate of all episodes played while
training (warm-up included, pi_rl sampling its noise). Writes summary.json (schema in the README)
and one plot per task; runs go to runs/bench_kinetix/<preset>/<task>/<method>/ and resume when
interrupted. Tasks of an earlier summary.json in --out with the same preset and seeds are kept, so
tasks can be run one call at a time, and so can methods: a task's methods of an earlier call at the
same env_steps are kept beside this call's; every task records its own env_steps and commands.
Calls that run at once (one method per core) write to folders of their own; `--merge DIR ...
--out OUT` then joins their summaries into OUT without training (same preset, seeds, env noise
and timing; a task's methods at the same env_steps).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from arli import checkpoint, presets
from arli.envs import registry
from arli.experiments import compare
from arli.methods import get_method

METHODS = ("dsrl", "dsrl_rtc", "arli", "arli_rtc", "residual")


def _base(methods: dict) -> dict:
    """The task's base success: naive asynchronous execution (what dsrl, arli and residual start
    from) and with RTC (what the *_rtc methods start from)."""
    plain = [r["base_success"] for m, r in methods.items() if not get_method(m).rtc]
    rtc = [r["base_success"] for m, r in methods.items() if get_method(m).rtc]
    return {"base_success": float(np.mean(plain)) if plain else None,
            "base_success_rtc": float(np.mean(rtc)) if rtc else None}


def _gap(methods: dict, a: str, b: str | None, key: str) -> dict | None:
    """Final success of method `a` minus that of `b` (None: a's own base policy), mean and stderr
    over seeds. Different methods' seeds are independent runs: stderr = sqrt(se_a^2 + se_b^2); the
    base gap is paired per seed."""
    per_seed = key.replace("_mean", "_per_seed")
    ra = methods.get(a)
    if ra is None or ra.get(per_seed) is None:
        return None
    x = np.asarray(ra[per_seed], float)
    se = lambda v: float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else 0.0
    if b is None:
        base = np.asarray(ra["base_success_per_seed"] if "base_success_per_seed" in ra else [ra["base_success"]] * len(x), float)
        return {"mean": float((x - base).mean()), "stderr": se(x - base)}
    rb = methods.get(b)
    if rb is None or rb.get(per_seed) is None:
        return None
    y = np.asarray(rb[per_seed], float)
    return {"mean": float(x.mean() - y.mean()), "stderr": float(np.hypot(se(x), se(y)))}


def _claim(methods: dict, key: str = "final_success_mean") -> dict:
    """The paper's claim on one task, as gaps in final success with their stderr over seeds: ARLI
    against naive async DSRL without RTC (the paper's central comparison, goal >= +0.2), ARLI with
    RTC against DSRL with RTC (the ARLI state's share when both use RTC), against residual RL, and
    against its base policy; also ARLI with RTC against naive DSRL, and the state ablations
    (intermediate actions or state alone) against DSRL where they ran."""
    out = {}
    for a, b in (("arli", "dsrl"), ("arli_rtc", "dsrl_rtc"), ("arli_rtc", "residual"), ("arli_rtc", None),
                 ("arli", None), ("arli_rtc", "dsrl"), ("arli", "residual"), ("arli_actions", "dsrl"),
                 ("arli_state", "dsrl")):
        g = _gap(methods, a, b, key)
        if g is not None:
            out[f"{a}_minus_{b or 'base'}"] = g
    return out


def _derive(rec: dict) -> None:
    """A task record's fields computed from its methods' numbers: base success and the claim's gaps
    (also over the sampled-noise evaluation where every method has one)."""
    rec.update(_base(rec["methods"]))
    rec["claim"] = _claim(rec["methods"])
    if all("final_success_sampled_mean" in r for r in rec["methods"].values()):
        rec["claim_sampled"] = _claim(rec["methods"], "final_success_sampled_mean")


def _commands(*recs: dict) -> list[str]:
    """The commands that made these task records (each its `commands`, or its one `command`)."""
    return sorted({c for r in recs for c in r.get("commands", [r.get("command")])} - {None})


HEADER = ("benchmark", "preset", "seeds", "d", "d_rl", "env_action_noise")
"""Fields that summaries must share to be merged."""


def merge(summaries: list[dict]) -> dict:
    """One summary from several of the same experiment (HEADER equal), each task's methods joined
    (a method in two summaries: the later one's), its commands listed and its fields re-derived.
    Refuses, naming the field, summaries of different experiments or a task at different budgets."""
    out = {k: v for k, v in summaries[0].items() if k != "tasks"} | {"tasks": {}}
    for s in summaries:
        for k in HEADER:
            if s.get(k) != out.get(k):
                raise SystemExit(f"cannot merge: {k} is {s.get(k)!r} in one summary and {out.get(k)!r} in another")
        for task, rec in s["tasks"].items():
            kept = out["tasks"].get(task)
            if kept is None:
                out["tasks"][task] = {**rec, "methods": dict(rec["methods"])}
                continue
            if kept["env_steps"] != rec["env_steps"]:
                raise SystemExit(f"cannot merge {task}: env_steps {kept['env_steps']} and {rec['env_steps']}")
            kept["methods"].update(rec["methods"])
            kept["commands"] = _commands(kept, rec)
            if "env_throughput" in rec:
                kept["env_throughput"] = rec["env_throughput"]
    for rec in out["tasks"].values():
        _derive(rec)
    out["wall_s"] = sum(s.get("wall_s", 0.0) for s in summaries)
    return out


def _plot_tasks(summary: dict, out: Path) -> None:
    for task, rec in summary["tasks"].items():
        view = {"methods": rec["methods"], "d": summary["d"], "d_rl": summary["d_rl"], "seeds": summary["seeds"]}
        compare.plot(view, out / f"{task.replace('/', '_')}.png", f"{task} ({summary['preset']})")


def override(cfg, items: list[str]):
    """`cfg` with each `FIELD=VALUE` of `items` set (`noise.warmup_clip=0.5` reaches into a nested
    config; VALUE is parsed as JSON where it parses, a list becoming a tuple, else kept as a string)."""
    for item in items:
        path, sep, raw = item.partition("=")
        if not sep:
            raise SystemExit(f"--set takes FIELD=VALUE, got {item!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        value = tuple(value) if isinstance(value, list) else value

        def put(obj, names):
            if not dataclasses.is_dataclass(obj) or not any(f.name == names[0] for f in dataclasses.fields(obj)):
                raise SystemExit(f"--set {item}: {type(obj).__name__} has no field {names[0]!r}")
            inner = value if len(names) == 1 else put(getattr(obj, names[0]), names[1:])
            return dataclasses.replace(obj, **{names[0]: inner})

        cfg = put(cfg, path.split("."))
    return cfg


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="cpu_kinetix")
    p.add_argument("--tasks", nargs="+", default=["l/mjc_swimmer", "l/mjc_walker", "l/car_launch"])
    p.add_argument("--methods", nargs="+", default=list(METHODS))
    p.add_argument("--env-steps", type=int, default=None)
    p.add_argument("--eval-every", type=int, default=None)
    p.add_argument("--seeds", type=int, nargs="+", default=None)
    p.add_argument("--env-action-noise", type=float, default=None,
                   help="Gaussian action noise in the env, training and evaluation (RTC's benchmark: 0.1)")
    p.add_argument("--utd", type=float, default=None, help="override the preset's UTD (e.g. a tiny CPU try of a GPU preset)")
    p.add_argument("--num-critics", type=int, default=None, help="override the preset's critic ensemble size")
    p.add_argument("--buffer-capacity", type=int, default=None,
                   help="override the replay capacity (the paper preset's 1M rows of 1382-dim states need ~11 GB per run)")
    p.add_argument("--base-policy", default=None, help="a base policy file instead of the task's shipped one")
    p.add_argument("--warmup-transitions", type=int, default=None, help="override the preset's warm-up transitions")
    p.add_argument("--eval-episodes", type=int, default=None, help="override the preset's evaluation episodes")
    p.add_argument("--set", nargs="+", default=[], metavar="FIELD=VALUE",
                   help="override config fields, nested with dots (a JSON value, else a string): "
                        "reward=sum env_dense_reward=true rl_obs=all noise.warmup_clip=0.5 sac.actor_lr=3e-4")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--ray-address", default=None)
    p.add_argument("--batch-methods", action=argparse.BooleanOptionalAction, default=None,
                   help="one program per group of equal shapes (default: on an accelerator, not on a CPU)")
    p.add_argument("--runs", default="runs/bench_kinetix", help="where the run directories go (resumed when present)")
    p.add_argument("--out", default=None,
                   help="results folder (default results/kinetix/finetune, with _noise<N> appended for env noise)")
    p.add_argument("--env-throughput", default=None,
                   help="a JSON of the env's own rate (benchmarks/aloha_throughput.py): its steps_per_s join each task's record")
    p.add_argument("--merge", nargs="+", default=None, metavar="DIR",
                   help="join the summary.json of these results folders into --out, without training")
    p.add_argument("--plot-only", action="store_true",
                   help="redraw the per-task plots of an existing summary.json and recompute its derived fields")
    args = p.parse_args(argv)
    if args.out is None:
        # a run with env noise never merges with a noise-free summary, so it must not overwrite one
        args.out = "results/kinetix/finetune" + (f"_noise{args.env_action_noise:g}" if args.env_action_noise else "")
    if args.merge or args.plot_only:
        sources = args.merge or [args.out]
        missing = [d for d in sources if not (Path(d) / "summary.json").exists()]
        if missing:
            raise SystemExit(f"no summary.json in {', '.join(missing)}")
        summary = merge([json.loads((Path(d) / "summary.json").read_text()) for d in sources])
        if args.merge:
            summary["merged_from"] = list(args.merge)
            summary["merge_command"] = "python " + " ".join(sys.argv)
        _plot_tasks(summary, Path(args.out))
        checkpoint.write_json(Path(args.out) / "summary.json", summary)
        print(f"wrote {args.out}/summary.json from {', '.join(sources)}")
        return
    cfg = presets.get_preset(args.preset)
    if args.env_steps:
        cfg = dataclasses.replace(cfg, env_steps=args.env_steps)
    if args.eval_every:
        cfg = dataclasses.replace(cfg, eval_every=args.eval_every)
    if args.seeds:
        cfg = dataclasses.replace(cfg, seeds=tuple(args.seeds))
    if args.env_action_noise is not None:
        cfg = dataclasses.replace(cfg, env_action_noise=args.env_action_noise)
    for field in ("base_policy", "warmup_transitions", "eval_episodes"):
        if getattr(args, field) is not None:
            cfg = dataclasses.replace(cfg, **{field: getattr(args, field)})
    if args.buffer_capacity:
        cfg = dataclasses.replace(cfg, buffer_capacity=args.buffer_capacity)
    for field, value in (("utd", args.utd), ("num_critics", args.num_critics)):
        if value is not None:
            cfg = dataclasses.replace(cfg, sac=dataclasses.replace(cfg.sac, **{field: value}),
                                      residual_sac=dataclasses.replace(cfg.residual_sac, **{field: value}))
    cfg = override(cfg, args.set)
    t0 = time.time()
    summary = {"benchmark": "kinetix", "preset": args.preset, "command": "python " + " ".join(sys.argv),
               "machine": checkpoint.machine(), "seeds": list(cfg.seeds), "env_steps": cfg.env_steps,
               "d": cfg.timing.d, "d_rl": cfg.timing.d_rl, "tasks": {}}
    out = Path(args.out)
    previous = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    summary["env_action_noise"] = cfg.env_action_noise
    if (previous.get("preset"), previous.get("seeds"), previous.get("env_action_noise", 0.0)) == (
            args.preset, summary["seeds"], cfg.env_action_noise):
        # keep the other tasks of an earlier call (same preset, seeds and env noise); each task records its own budget
        for task, rec in previous.get("tasks", {}).items():
            rec.setdefault("env_steps", previous.get("env_steps"))
            rec.setdefault("command", previous.get("command"))
            for r in rec["methods"].values():
                r.setdefault("base_success", r["curve"][0][1])  # the first curve point is the base policy
            _derive(rec)
            summary["tasks"][task] = rec
    for task in args.tasks:
        tcfg = dataclasses.replace(cfg, env=registry.task_env(task))
        noise = f"_noise{cfg.env_action_noise:g}" if cfg.env_action_noise else ""
        runs = Path(args.runs) / (args.preset + noise) / task.replace("/", "_")
        results = compare.run_methods(tcfg, args.methods, runs, workers=args.workers, ray_address=args.ray_address,
                                  batch_methods=args.batch_methods)
        s = compare.summarise("kinetix", tcfg, results, None)
        kept = summary["tasks"].get(task, {})
        kept = kept.get("methods", {}) if kept.get("env_steps") == tcfg.env_steps else {}
        summary["tasks"][task] = {
            "env_steps": tcfg.env_steps, "command": summary["command"], "machine": summary["machine"],
            "methods": {**{m: r for m, r in kept.items() if m not in s["methods"]},
                        **{m: {k: r[k] for k in ("base_success", "base_success_per_seed", "base_noise", "final_success_mean", "final_success_stderr",
                                               "final_success_per_seed", "train_success_per_seed", "curve", "train_curve",
                                               "final_success_sampled_mean", "final_success_sampled_stderr",
                                               "final_success_sampled_per_seed", "curve_sampled", "successes_per_hour_mean",
                                               "successes_per_hour_per_seed", "wall_s", "env_steps_per_s",
                                               "updates_per_s", "diagnostics") if k in r} | {"command": summary["command"]}
                           for m, r in s["methods"].items()}},
        }
        if args.env_throughput:
            rate = json.loads(Path(args.env_throughput).read_text())
            summary["tasks"][task]["env_throughput"] = {"file": args.env_throughput, "command": rate.get("command"),
                                                        "steps_per_s": rate["steps_per_s"]}
        if kept:
            summary["tasks"][task]["commands"] = _commands(previous["tasks"][task], summary["tasks"][task])
        _derive(summary["tasks"][task])
        _plot_tasks({**summary, "tasks": {task: summary["tasks"][task]}}, out)
        summary["wall_s"] = time.time() - t0
        checkpoint.write_json(out / "summary.json", summary)
        print(compare.table(s), flush=True)
    print(f"wrote {out}/summary.json ({time.time() - t0:.0f} s)")


if __name__ == "__main__":
    main()

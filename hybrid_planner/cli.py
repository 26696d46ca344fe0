"""Command line: ``hybrid-planner {demo,commonroad,highway,benchmark,openloop} ...`` (``--help``
on each)."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import warnings
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from hybrid_planner.config import ConfigError, PlannerConfig
from hybrid_planner.metrics import to_json
from hybrid_planner.prediction import METHODS
from hybrid_planner.types import ValidationError

HIGHWAY_ENVS = ("highway-fast-v0", "merge-v0", "roundabout-v0", "intersection-v0")
#: commonroad-io's ``CostFunction`` names (tests check the two agree; no CommonRoad import here)
COST_FUNCTIONS = ("JB1", "SA1", "WX1", "SM1", "SM2", "SM3", "MW1", "TR1", "TR2")


class CliError(Exception):
    """A user error reported as one line with a non-zero exit."""


def parse_seeds(text: str) -> list[int]:
    """``"0-49"``, ``"3"`` or ``"0,2,5-7"`` -> a list of seeds."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                a, b = part.split("-", 1)
                lo, hi = int(a), int(b)
                if hi < lo:
                    raise ValueError
                seeds.extend(range(lo, hi + 1))
            else:
                seeds.append(int(part))
    except ValueError:
        raise CliError(f"--seeds: cannot parse {text!r} (use e.g. 0-49 or 0,3,5-7)")
    return seeds


def _config(args: argparse.Namespace) -> PlannerConfig:
    cfg = PlannerConfig.from_yaml(args.config) if args.config else PlannerConfig()
    if getattr(args, "learned", None):
        if not Path(args.learned).is_file():
            raise CliError(f"--learned: {args.learned}: no such checkpoint file")
        cfg = replace(cfg, learned=replace(cfg.learned, checkpoint=args.learned))
    if getattr(args, "learned_reward", None):
        if not Path(args.learned_reward).is_file():
            raise CliError(f"--learned-reward: {args.learned_reward}: no such checkpoint file")
        cfg = replace(cfg, learned=replace(cfg.learned, reward_checkpoint=args.learned_reward))
    if getattr(args, "prediction", None):
        cfg = replace(cfg, prediction=replace(cfg.prediction, method=args.prediction))
    return cfg


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def check_output(path: str | None, option: str) -> None:
    """Before a run: create the folder of an output file and check that it can be written.

    Raises:
        CliError: the path is a folder, its folder cannot be created, or it is not writable.
    """
    if not path:
        return
    p = Path(path)
    if p.is_dir():
        raise CliError(f"{option}: {p} is a directory")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CliError(f"{option}: cannot create the folder of {p}: {exc}") from None
    if not os.access(p.parent, os.W_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise CliError(f"{option}: {p} is not writable")


def check_output_dir(path: str | None, option: str) -> None:
    """Before a run: create an output folder and check that it can be written (CliError)."""
    if not path:
        return
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CliError(f"{option}: cannot create {p}: {exc}") from None
    if not os.access(p, os.W_OK):
        raise CliError(f"{option}: {p} is not writable")


def _write_json(path: str | None, data: Any, option: str = "--json") -> None:
    """Strict JSON (NaN and infinities become null).

    Raises:
        CliError: the file cannot be written.
    """
    if not path:
        return
    p = Path(path)
    text = json.dumps(to_json(data), indent=2, allow_nan=False) + "\n"
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    except OSError as exc:
        raise CliError(f"{option}: cannot write {p}: {exc}") from None


def _table(rows: list[tuple[str, Any]]) -> str:
    width = max(len(k) for k, _ in rows)
    lines = []
    for k, v in rows:
        if isinstance(v, float):
            v = f"{v:.3f}"
        lines.append(f"  {k:<{width}}  {v}")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------
# commands


def cmd_commonroad(args: argparse.Namespace) -> int:
    from hybrid_planner.runners.commonroad import run_scenario

    if not Path(args.scenario).is_file():
        raise CliError(f"{args.scenario}: no such file")
    cfg = _config(args)
    for path, option in (
        (args.out, "--out"),
        (args.json, "--json"),
        (args.log, "--log"),
        (args.plot, "--plot"),
        (args.video, "--video"),
    ):
        check_output(path, option)
    run = run_scenario(
        args.scenario,
        cfg,
        solution_path=args.out,
        vehicle_type=args.vehicle_type,
        cost_function=args.cost_function,
        log_path=args.log,
        check=not args.no_check,
        keep_results=bool(args.plot or args.video),
    )
    m = run.metrics
    keys = [
        "scenario",
        "prediction",
        "success",
        "goal_reached",
        "termination",
        "collision",
        "offroad",
        "feasible",
        "steps",
        "distance_m",
        "mean_speed",
        "cycle_ms_p50",
        "cycle_ms_p95",
        "cycle_cpu_ms_p50",
        "cycle_cpu_ms_p95",
        "solver_stage_ms_p50",
        "solver_stage_ms_p95",
    ]
    if m.get("solution_error"):
        keys.append("solution_error")
    print(_table([(k, m.get(k)) for k in keys]))
    errors = []
    try:  # the summary is out; whatever fails now, the rest is still written
        _write_json(args.json, m)
    except CliError as exc:
        errors.append(str(exc))
    if args.plot or args.video:
        from hybrid_planner.viz import commonroad_plot, commonroad_video

        if args.plot:
            commonroad_plot(run, args.plot)
            print(f"plot: {args.plot}")
        if args.video:
            commonroad_video(run, args.video)
            print(f"video: {args.video}")
    if args.out and m.get("solution_error"):
        errors.append(f"--out: solution {args.out} not written: {m['solution_error']}")
    if errors:
        raise CliError("; ".join(errors))
    return 0


def cmd_highway(args: argparse.Namespace) -> int:
    from hybrid_planner.configs import highway_env_config
    from hybrid_planner.planner import HybridPlanner
    from hybrid_planner.runners.highway import run_many

    if args.env not in HIGHWAY_ENVS:
        raise CliError(f"--env: {args.env!r} is not one of {', '.join(HIGHWAY_ENVS)}")
    cfg = highway_env_config(_config(args))
    if getattr(args, "prediction", None):  # an explicit --prediction wins over the preset's
        cfg = replace(cfg, prediction=replace(cfg.prediction, method=args.prediction))
    seeds = parse_seeds(args.seeds)
    check_output(args.json, "--json")
    summary = run_many(
        lambda: HybridPlanner(cfg),
        args.env,
        seeds,
        baseline=args.baseline,
        policy_frequency=args.policy_frequency,
        max_steps=args.max_steps,
    )
    print(json.dumps(to_json(_summary_view(summary)), indent=2))
    _write_json(args.json, summary)
    return 0


def _summary_view(summary: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in summary.items() if k not in ("episodes",)}


def cmd_demo(args: argparse.Namespace) -> int:
    from hybrid_planner.configs import highway_env_config
    from hybrid_planner.planner import HybridPlanner
    from hybrid_planner.runners.highway import run_episode, run_idm_baseline
    from hybrid_planner.viz import highway_plot, save_video

    out = Path(args.out_dir)
    check_output_dir(args.out_dir, "--out-dir")
    cfg = highway_env_config(_config(args))
    if getattr(args, "prediction", None):  # an explicit --prediction wins over the preset's
        cfg = replace(cfg, prediction=replace(cfg.prediction, method=args.prediction))
    print(f"closed loop: {args.env}, seed {args.seed}, our planner vs highway-env's IDM/MOBIL ego")
    ours = run_episode(
        HybridPlanner(cfg),
        args.env,
        args.seed,
        max_steps=args.steps,
        record_frames=not args.no_video,
        log_path=out / "cycles.jsonl",
    )
    base = run_idm_baseline(args.env, args.seed, max_steps=args.steps)
    mo, mb = ours.metrics(), base.metrics()
    keys = [
        "crashed",
        "arrived",
        "completed",
        "steps",
        "distance_m",
        "mean_speed",
        "cycle_ms_p50",
        "cycle_ms_p95",
        "cycle_cpu_ms_p50",
    ]
    width = max(len(k) for k in keys)
    print(f"  {'metric':<{width}}  {'hybrid-planner':>14}  {'IDM/MOBIL':>10}")
    for k in keys:
        a, b = mo.get(k), mb.get(k)
        fa = f"{a:.2f}" if isinstance(a, float) else str(a)
        fb = f"{b:.2f}" if isinstance(b, float) else str(b)
        print(f"  {k:<{width}}  {fa:>14}  {fb:>10}")
    _write_json(str(out / "metrics.json"), {"hybrid_planner": mo, "idm_mobil": mb}, "--out-dir")
    highway_plot(ours, out / "demo.png", log_path=out / "cycles.jsonl", baseline=base)
    print(f"plot: {out / 'demo.png'}")
    if ours.frames:
        video = save_video(ours.frames, out / "demo.mp4", fps=10)
        print(f"video: {video}")
    print(f"metrics: {out / 'metrics.json'}; per-cycle log: {out / 'cycles.jsonl'}")
    return 0


def _scenario_files(folder: str) -> tuple[Path, list[Path]]:
    """The folder and its ``*.cr.xml`` files (recursively, sorted); CliError for a missing
    folder or one without scenario files."""
    root = Path(folder)
    if not root.is_dir():
        raise CliError(f"{folder}: no such directory")
    files = sorted(root.rglob("*.cr.xml"))
    if not files:
        raise CliError(f"{folder}: no *.cr.xml scenario files found")
    return root, files


def cmd_benchmark(args: argparse.Namespace) -> int:
    from hybrid_planner.runners.benchmark import run_benchmark

    root, files = _scenario_files(args.dir)
    cfg = _config(args)
    check_output(args.json, "--json")
    check_output_dir(args.out_dir, "--out-dir")
    table = run_benchmark(files, cfg, workers=args.workers, out_dir=args.out_dir, root=root)
    print(table["summary_text"])
    _write_json(args.json, table)
    return 0


def _only(text: str | None) -> tuple[str, ...] | None:
    """``--only``: None (every file), the learned pathway's held-out files for ``holdout``
    (learning.dataset.HOLDOUT), or comma-separated file stems."""
    if not text:
        return None
    if text == "holdout":
        from learning.dataset import HOLDOUT

        return HOLDOUT
    return tuple(s.strip() for s in text.split(",") if s.strip())


def cmd_openloop(args: argparse.Namespace) -> int:
    from hybrid_planner.runners.openloop import plot_summary, run_openloop, summary_table

    root, _ = _scenario_files(args.dir)
    try:
        horizons = [float(h) for h in args.horizons.split(",")]
    except ValueError:
        raise CliError(f"--horizons: cannot parse {args.horizons!r} (use e.g. 1,2,3)") from None
    cfg = _config(args)
    check_output(args.json, "--json")
    check_output(args.plot, "--plot")
    try:
        result = run_openloop(
            root,
            cfg,
            cruise=args.cruise,
            horizons_s=horizons,
            stride_s=args.stride,
            max_samples_per_file=args.max_samples_per_file,
            only=_only(args.only),
            answer=args.answer,
        )
    except ValueError as exc:
        raise CliError(str(exc)) from None
    print(summary_table(result))
    _write_json(args.json, result)
    if args.plot:
        plot_summary(result, args.plot)
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from learning.dataset import HOLDOUT, STRIDE_S, DatasetError, file_stem
    from learning.model import ModelConfig
    from learning.reward_data import DEFAULT_STRIDE_S
    from learning.reward_head import HeadTrainConfig
    from learning.train import TrainConfig, plot_history, train_on_files

    if args.stage == "reward" and args.conditioned:
        raise CliError("--conditioned: only for --stage generator")
    if args.stage == "reward" and args.plot:
        raise CliError("--plot: only for --stage generator")
    root, files = _scenario_files(args.dir)
    if args.holdout == "default":
        holdout: tuple[str, ...] = HOLDOUT
    elif args.holdout == "none":
        holdout = ()
    else:
        holdout = tuple(h.strip() for h in args.holdout.split(",") if h.strip())
        unknown = sorted(set(holdout) - {file_stem(f) for f in files})
        if unknown:
            raise CliError(f"--holdout: no such file under {args.dir}: {', '.join(unknown)}")
    reward = args.stage == "reward"
    stride = args.stride if args.stride is not None else (DEFAULT_STRIDE_S if reward else STRIDE_S)
    if not (math.isfinite(stride) and stride > 0):
        raise CliError(f"--stride: must be finite and > 0, got {stride}")
    default_epochs = (HeadTrainConfig() if reward else TrainConfig()).epochs
    epochs = args.epochs if args.epochs is not None else default_epochs
    check_output(args.out, "--out")
    check_output(args.json, "--json")
    check_output(args.plot, "--plot")
    if args.stage == "reward":
        return _train_reward(args, files, holdout, stride, epochs)
    try:
        result = train_on_files(
            files,
            args.out,
            holdout=holdout,
            model_cfg=ModelConfig(conditioned=args.conditioned),
            train_cfg=TrainConfig(epochs=epochs, seed=args.seed),
            stride_s=stride,
        )
    except DatasetError as exc:
        raise CliError(str(exc)) from None
    final = result["final"]
    print(
        f"trained on {result['train_samples']} samples of {len(result['train_files'])} files "
        f"in {result['seconds']:.0f} s -> {result['checkpoint']}"
    )
    if final is not None:
        l2 = " / ".join(f"{a:.2f}" for a in final["l2_top1"])
        cv = " / ".join(f"{a:.2f}" for a in final["l2_cv"])
        print(
            f"held out ({result['holdout_samples']} samples of {len(result['holdout_files'])} "
            f"files): min ADE {final['min_ade']:.2f} m; most likely mode L2 at "
            f"{final['l2_times_s']} s: {l2} m (constant velocity {cv} m)"
        )
    _write_json(args.json, result)
    if args.plot:
        plot_history(result, args.plot)
    return 0


def _train_reward(
    args: argparse.Namespace,
    files: list[Path],
    holdout: tuple[str, ...],
    stride: float,
    epochs: int,
) -> int:
    """``train --stage reward``: the learned reward head (learning.reward_head)."""
    from learning.dataset import DatasetError
    from learning.reward_head import HeadTrainConfig, train_head_on_files

    try:
        result = train_head_on_files(
            files,
            args.out,
            holdout=holdout,
            train_cfg=HeadTrainConfig(epochs=epochs, seed=args.seed),
            stride_s=stride,
        )
    except DatasetError as exc:
        raise CliError(str(exc)) from None
    print(
        f"trained the reward head on {result['train_samples']} samples of "
        f"{len(result['train_files'])} files in {result['seconds']:.0f} s -> "
        f"{result['checkpoint']}"
    )
    final = result["final"]
    if final is not None:
        nll = " / ".join(f"{final[w]['nll']:.2f}" for w in ("learned", "rule", "constant"))
        auc = final["flags"]
        print(
            f"held out ({result['holdout_samples']} samples of {len(result['holdout_files'])} "
            f"files, {final['candidates']} candidates): Laplace NLL of the hindsight log-cost "
            f"learned / rule / constant scale {nll}; the chosen plan's scale flags a hindsight "
            f"contact with ROC AUC {auc['learned']['contact']:.2f} (rule "
            f"{auc['rule']['contact']:.2f}, {auc['n_contact']} contacts)"
        )
    _write_json(args.json, result)
    return 0


# ------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (every option has help)."""
    p = argparse.ArgumentParser(
        prog="hybrid-planner",
        description="Fast/slow hybrid trajectory planner (FASIONAD-style): closed-loop runs "
        "in highway-env and on CommonRoad scenarios.",
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def common(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--config", help="planner configuration YAML (unknown keys are errors)")
        sp.add_argument(
            "--learned",
            metavar="CKPT",
            help="add the learned fast pathway's candidates (a 'train' checkpoint)",
        )
        sp.add_argument(
            "--learned-reward",
            metavar="CKPT",
            help="the learned reward head's Laplace scale as the candidates' uncertainty "
            "(a 'train --stage reward' checkpoint)",
        )

    d = sub.add_parser("demo", help="highway-env closed loop: metrics table, plot and video")
    common(d)
    d.add_argument("--env", default="highway-fast-v0", choices=HIGHWAY_ENVS, help="environment")
    d.add_argument("--seed", type=int, default=0, help="episode seed")
    d.add_argument(
        "--steps", type=positive_int, default=None, help="cap on policy steps (10 Hz), >= 1"
    )
    d.add_argument("--out-dir", default="out/demo", help="where plot, video and JSON go")
    d.add_argument("--no-video", action="store_true", help="do not record a video")
    d.set_defaults(func=cmd_demo)

    c = sub.add_parser("commonroad", help="closed loop on one CommonRoad scenario")
    common(c)
    c.add_argument("scenario", help="CommonRoad scenario XML")
    c.add_argument("--out", help="solution XML to write")
    c.add_argument("--json", help="metrics JSON to write")
    c.add_argument(
        "--prediction",
        choices=METHODS,
        default=None,
        help="agent prediction; 'recorded' uses the log's future (privileged)",
    )
    c.add_argument("--plot", help="PNG plot of the run")
    c.add_argument("--video", help="MP4 (or .gif) animation of the run")
    c.add_argument("--log", help="JSON lines, one record per planning cycle")
    c.add_argument(
        "--vehicle-type",
        default="BMW_320i",
        choices=("BMW_320i", "FORD_ESCORT", "VW_VANAGON"),
        help="CommonRoad vehicle",
    )
    c.add_argument(
        "--cost-function",
        default="SM1",
        choices=COST_FUNCTIONS,
        help="CommonRoad cost function id written into the solution",
    )
    c.add_argument("--no-check", action="store_true", help="skip commonroad_dc's solution checks")
    c.set_defaults(func=cmd_commonroad)

    h = sub.add_parser("highway", help="closed loop in highway-env over many seeds")
    common(h)
    h.add_argument("--env", required=True, help=f"one of {', '.join(HIGHWAY_ENVS)}")
    h.add_argument("--seeds", default="0-49", help="seeds, e.g. 0-49 or 0,3,5-7")
    h.add_argument("--json", help="metrics JSON to write")
    h.add_argument(
        "--baseline",
        action="store_true",
        help="also run highway-env's IDM/MOBIL ego on the same seeds",
    )
    h.add_argument(
        "--policy-frequency", type=positive_int, default=10, help="[Hz] planning frequency"
    )
    h.add_argument(
        "--max-steps",
        type=positive_int,
        default=None,
        help="cap on policy steps, >= 1 (an episode cut short this way is not completed)",
    )
    h.add_argument(
        "--prediction", choices=("kalman", "lane_cv"), default=None, help="agent prediction"
    )
    h.set_defaults(func=cmd_highway)

    b = sub.add_parser("benchmark", help="closed loop on every *.cr.xml under DIR, in parallel")
    common(b)
    b.add_argument("dir", help="folder searched recursively for *.cr.xml")
    b.add_argument(
        "--workers", type=positive_int, default=os.cpu_count() or 1, help="parallel processes"
    )
    b.add_argument("--prediction", choices=METHODS, default=None, help="agent prediction")
    b.add_argument("--json", help="table JSON to write")
    b.add_argument(
        "--out-dir",
        default=None,
        help="write each solution XML here, at its scenario's path relative to DIR",
    )
    b.set_defaults(func=cmd_benchmark)

    o = sub.add_parser(
        "openloop",
        help="open-loop L2 and collision rate on recorded vehicles of every *.cr.xml under DIR",
    )
    common(o)
    o.add_argument("dir", help="folder searched recursively for *.cr.xml")
    o.add_argument("--json", help="summary and per-sample rows JSON to write")
    o.add_argument("--plot", help="PNG bar chart of the mean L2 per horizon")
    o.add_argument(
        "--prediction", choices=("kalman", "lane_cv"), default=None, help="agent prediction"
    )
    o.add_argument(
        "--cruise",
        choices=("current", "config"),
        default="current",
        help="planner cruise speed: the vehicle's recorded speed now, or the config's",
    )
    o.add_argument("--horizons", default="1,2,3", help="[s] horizons, multiples of each file's dt")
    o.add_argument(
        "--stride", type=float, default=2.0, help="[s] between two samples of one vehicle"
    )
    o.add_argument(
        "--max-samples-per-file",
        type=positive_int,
        default=20,
        help="samples per file, spread evenly over the file's",
    )
    o.add_argument(
        "--only",
        help="just these files: comma-separated stems (name without .cr.xml), or 'holdout' "
        "(the files the learned pathway's training holds out by default)",
    )
    o.add_argument(
        "--answer",
        choices=("none", "reasoner", "hindsight"),
        default="none",
        help="slow-pathway answer per sample: none, the rule-based reasoner's, or the "
        "meta-actions the recorded future shows (privileged)",
    )
    o.set_defaults(func=cmd_openloop)

    t = sub.add_parser(
        "train",
        help="train the learned fast pathway (generator or reward head) on the *.cr.xml files "
        "under DIR",
    )
    t.add_argument("dir", help="folder searched recursively for *.cr.xml")
    t.add_argument("--out", required=True, help="checkpoint file to write (.pt)")
    t.add_argument(
        "--holdout",
        default="default",
        help="files held out for validation: 'default' (learning.dataset.HOLDOUT), 'none', "
        "or comma-separated file stems",
    )
    t.add_argument(
        "--stage",
        choices=("generator", "reward"),
        default="generator",
        help="what to train: the trajectory generator (learning.train) or the reward head "
        "with its Laplace scale (learning.reward_head)",
    )
    t.add_argument("--epochs", type=positive_int, help="training epochs (generator 20, reward 10)")
    t.add_argument("--seed", type=int, default=0, help="random seed")
    t.add_argument(
        "--stride",
        type=float,
        help="[s] between two samples of one vehicle (generator 0.2, reward 1.0)",
    )
    t.add_argument(
        "--conditioned",
        action="store_true",
        help="condition the generator on the slow pathway's answer (meta-actions, planning state)",
    )
    t.add_argument("--json", help="training summary and per-epoch history JSON to write")
    t.add_argument("--plot", help="PNG training curves")
    t.set_defaults(func=cmd_train)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``hybrid-planner`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    try:
        return int(args.func(args))
    except (CliError, ConfigError, ValidationError) as exc:
        print(f"hybrid-planner: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:
        # missing or malformed scenario file, a learned checkpoint that cannot be used: one line
        if _is_scenario_error(exc) or _is_checkpoint_error(exc):
            print(f"hybrid-planner: error: {exc}", file=sys.stderr)
            return 2
        raise


def _is_checkpoint_error(exc: BaseException) -> bool:
    mod = sys.modules.get("learning.train")  # loaded whenever a checkpoint was
    return mod is not None and isinstance(exc, mod.CheckpointError)


def _is_scenario_error(exc: BaseException) -> bool:
    try:
        from hybrid_planner.adapters.commonroad import ScenarioFileError
    except ImportError:  # CommonRoad extras not installed: it cannot be one
        return False
    return isinstance(exc, ScenarioFileError)


if __name__ == "__main__":
    raise SystemExit(main())

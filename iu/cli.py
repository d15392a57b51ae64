"""The `iu` command line: train, eval, video, tasks, sweep, plot, bench."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path


def _cmd_tasks(args: argparse.Namespace) -> int:
    from iu.tasks import suite

    if args.kind == "pad" and not args.pad:
        raise ValueError("--kind pad lists the pad tasks of a scene with a pad: add --pad")
    for task in suite(args.kind, blocks=args.blocks, pad=args.pad):
        print(task)
    return 0


def _train_config(args: argparse.Namespace, agent_fields: list[str], train_fields: list[str]):
    from iu.experiments import presets
    from iu.experiments.cliargs import agent_from_args, overrides
    from iu.experiments.train import TrainConfig

    train_over = overrides(args, train_fields)
    if args.full:
        if "steps" in train_over:
            raise ValueError("give either --full or --steps, not both")
        train_over["steps"] = presets.get(train_over.get("experiment", presets.DEFAULT_EXPERIMENT)).full_steps
    agent = agent_from_args(args, agent_fields)
    return TrainConfig(**train_over) if agent is None else TrainConfig(**train_over, agent=agent)


def _cmd_train(args: argparse.Namespace, agent_fields, train_fields) -> int:
    from iu.experiments.cliargs import overrides
    from iu.experiments.train import load_run_config, train

    if args.resume:
        config = load_run_config(args.resume)
        changed = overrides(args, train_fields)
        allowed = {"steps", "threads", "eval_compose"}  # how it runs and is tested, not what it learns
        if set(changed) - allowed or overrides(args, agent_fields) or args.agent_preset is not None:
            raise ValueError("with --resume only --steps (or --full), --threads and --eval-compose may be given; "
                             "the rest is the run's own config")
        if args.full:
            from iu.experiments import presets

            changed["steps"] = presets.get(config.experiment).full_steps
        config = dataclasses.replace(config, out=str(args.resume), **changed)
        run_dir = train(config, resume=True, progress=not args.quiet)
    else:
        run_dir = train(_train_config(args, agent_fields, train_fields), progress=not args.quiet)
    print(f"run folder: {run_dir}  (metrics.jsonl, config.json, tb/, checkpoint.pt)")
    print(f"next: iu eval {run_dir}   |   tensorboard --logdir {run_dir}/tb")
    return 0


def _check_compose(args: argparse.Namespace) -> None:
    """`--compose STEPS` (of eval and video) checked before a run is loaded."""
    if args.compose is not None and args.compose < 1:
        raise ValueError(f"--compose holds each choice for STEPS >= 1 steps, got {args.compose}")


def _cmd_eval(args: argparse.Namespace) -> int:
    from iu.experiments.evaluate import Evaluator, head_policy
    from iu.experiments.run import load_run

    import torch

    if args.scripted and args.compose is not None:
        raise ValueError("--compose plays a run's heads; the scripted pusher has none")
    if args.scripted:
        return _cmd_eval_scripted(args)
    if args.run is None:
        raise ValueError("give a run folder (iu eval DIR), or --scripted --experiment NAME")
    if args.experiment or args.task or args.action_repeat is not None:
        raise ValueError("--experiment, --task and --action-repeat go with --scripted; a run folder's heads "
                         "and playroom are its own")
    _check_compose(args)
    run = load_run(args.run)
    evaluator = Evaluator(run.make_env, len(run.task_names), run.intentional_index,
                          args.episodes, args.intentional_episodes, threads=torch.get_num_threads())
    result = evaluator.run(head_policy(run.learner, args.compose), seed=args.seed)
    if args.json:
        rows = [
            {"task": name, "test_reward": float(r), "success": float(s), "episodes": int(n),
             "intentional": i == run.intentional_index}
            for i, (name, r, s, n) in enumerate(zip(run.task_names, result.reward, result.success, result.episodes))
        ]
        print(json.dumps({"run": str(run.path), "step": run.step, "compose": args.compose, "heads": rows}, indent=2))
        return 0
    width = max(len(n) for n in run.task_names) + 2
    played = "" if args.compose is None else f", composed: each head's critic picks the acting head every {args.compose} steps"
    print(f"# {run.path}  step {run.step}  ({args.episodes} episodes a head, "
          f"{args.intentional_episodes} for the intentional head, marked *{played})")
    print(f"{'task':<{width}} {'test_reward':>11} {'success':>8}")
    for i, (name, r, s) in enumerate(zip(run.task_names, result.reward, result.success)):
        mark = "*" if i == run.intentional_index else ""
        print(f"{name + mark:<{width}} {r:>11.3f} {s:>8.2f}")
    return 0


def _cmd_eval_scripted(args: argparse.Namespace) -> int:
    """`iu eval --scripted`: the scripted pusher's level on the test episodes an agent gets."""
    from iu.experiments.scripted import scripted_level

    import torch

    experiment, task, scale, repeat = args.experiment, args.task, None, args.action_repeat
    if args.run is not None:  # the run's scene, intentional task and decision interval, unless given
        from iu.experiments.train import load_run_config

        config = load_run_config(args.run)
        if config.env is not None:
            raise ValueError(f"--scripted is the playroom's pusher; {args.run} trains on --env {config.env}")
        config = config.resolved()
        experiment, task, scale = experiment or config.experiment, task or config.intentional, config.scale
        repeat = repeat if repeat is not None else config.action_repeat
    if experiment is None:
        raise ValueError("--scripted needs --experiment NAME (or a run folder)")
    level = scripted_level(experiment, task, args.intentional_episodes, args.seed, scale,
                           threads=torch.get_num_threads(), action_repeat=1 if repeat is None else repeat)
    if args.json:
        print(json.dumps({"scripted": True, **dataclasses.asdict(level)}, indent=2))
        return 0
    every = "" if level.action_repeat == 1 else f", deciding every {level.action_repeat} x 0.05 s"
    print(f"# scripted pusher, {level.experiment}, {level.episodes} test episodes (seed {level.seed}){every}")
    print(f"{'task':<{len(level.task) + 2}} {'test_reward':>11} {'success':>8}")
    print(f"{level.task:<{len(level.task) + 2}} {level.reward:>11.3f} {level.success:>8.2f}")
    return 0


def _cmd_video(args: argparse.Namespace) -> int:
    from iu.experiments.run import load_run
    from iu.experiments.video import write_strip, write_video

    for flag in ("task", "out"):
        if getattr(args, flag) is not None and not getattr(args, flag).strip():
            raise ValueError(f"--{flag} must not be empty")
    _check_compose(args)
    run = load_run(args.run)
    if args.task is None:
        task = run.task_names[run.intentional_index]
    else:  # the head's own name, so that every spelling of a task names one file
        task = run.task_names[run.head_index(args.task)]
    stem = Path(args.run) / ("video-" + "".join(c if c.isalnum() else "_" for c in task).strip("_")
                             + ("" if args.compose is None else f"-composed{args.compose}"))
    if args.strip:
        out = write_strip(run, task, args.out or stem.with_suffix(".png"), seed=args.seed, compose=args.compose)
    else:
        out = write_video(run, task, args.out or stem.with_suffix(".mp4"), seed=args.seed, camera=args.camera,
                          compose=args.compose)
    print(out)
    return 0


def build_parser() -> tuple[argparse.ArgumentParser, list[str], list[str]]:
    from iu.experiments.cliargs import add_agent_flags, add_dataclass_flags
    from iu.experiments.train import TrainConfig

    parser = argparse.ArgumentParser(
        prog="iu",
        description="The Intentional Unintentional agent: multi-head DDPG in a MuJoCo playroom.",
        epilog="Benchmarks: python -m bench (from the repository root; --help for its options).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("tasks", help="print a task suite, one canonical task a line")
    p.add_argument("--blocks", type=int, default=2, help="number of blocks (default 2)")
    p.add_argument("--pad", action="store_true", help="the scene has a goal pad")
    p.add_argument("--kind", default="full", help="suite kind: full, pairs, near-far, pad (default full)")

    p = sub.add_parser(
        "train", help="train an IU agent (default: fig3-left, 18 tasks, a short run)",
        description="Train an IU agent on one of the paper's experiments. The agent is the default "
        "one (docs/learning.md) or, with --agent paper, exactly the paper's; every hyperparameter "
        "can be overridden by its flag.",
    )
    p.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its last checkpoint")
    p.add_argument("--full", action="store_true", help="train for the preset's full budget (1M steps)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    train_fields = add_dataclass_flags(p.add_argument_group("run"), TrainConfig)
    agent_fields = add_agent_flags(p.add_argument_group("agent hyperparameters"))

    p = sub.add_parser("eval", help="test every head of a run greedily and print a table",
                       description="Test every head of a run greedily and print a table; with "
                       "--scripted, the scripted pusher's level on the same test episodes instead.")
    p.add_argument("run", metavar="DIR", nargs="?", help="run folder written by iu train")
    p.add_argument("--scripted", action="store_true",
                   help="the scripted pusher (reads the true positions): what is attainable on the "
                   "task; its test episodes are those of the intentional head")
    p.add_argument("--experiment", help="with --scripted: the preset whose scene to use")
    p.add_argument("--task", help="with --scripted: the task (default the preset's intentional task)")
    p.add_argument("--action-repeat", type=int, metavar="N",
                   help="with --scripted: the pusher decides every N x 0.05 s, as an agent trained with "
                   "--action-repeat N (default: the run folder's, else 1)")
    p.add_argument("--episodes", type=int, default=10, help="test episodes per head (default 10)")
    p.add_argument("--intentional-episodes", type=int, default=50,
                   help="test episodes of the intentional head (default 50)")
    p.add_argument("--seed", type=int, default=12345, help="seed of the test scenes")
    p.add_argument("--compose", type=int, metavar="STEPS",
                   help="play each head's task with the heads composed: every STEPS steps its critic picks "
                   "the head whose action it values most, argmax_j Q_i(s, mu_j(s)), and that head acts")
    p.add_argument("--json", action="store_true", help="machine-readable output")

    p = sub.add_parser("video", help="an MP4 (or --strip, a PNG film strip) of one head acting")
    p.add_argument("run", metavar="DIR", help="run folder written by iu train")
    p.add_argument("--task", help="the head's task text (default: the intentional task)")
    p.add_argument("--strip", action="store_true", help="write a film strip with xy trajectories instead")
    p.add_argument("--out", help="output file (default: in the run folder)")
    p.add_argument("--seed", type=int, default=0, help="seed of the scene")
    p.add_argument("--camera", default="angled", choices=["top", "angled"], help="camera of the video")
    p.add_argument("--compose", type=int, metavar="STEPS",
                   help="the head's task played with the heads composed by its critic, a choice every STEPS "
                   "steps (as iu eval --compose)")

    from iu.experiments import plots, sweep

    sweep.add_parser(sub)
    plots.add_parser(sub)
    return parser, agent_fields, train_fields


def _interrupt_on_signals() -> None:
    """SIGTERM and SIGINT both end a command as Ctrl-C does: a sweep stops its workers and
    records the interruption, a run keeps its last checkpoint. (A job started with `&` from a
    script inherits SIGINT ignored, and a plain `kill` sends SIGTERM, which would otherwise end
    the driver at once and leave a sweep's workers training on their own.)"""
    import signal

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, interrupt)


def main(argv: list[str] | None = None) -> int:
    parser, agent_fields, train_fields = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    if argv is None:  # the real command line, not a test calling main()
        _interrupt_on_signals()
    try:
        code = _dispatch(args, agent_fields, train_fields)
        sys.stdout.flush()  # here, so that a closed pipe is caught below, not at exit
        return code
    except ValueError as exc:
        print(f"iu {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader went away (`iu eval DIR | head -1`): not an error of ours
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        again = "rerun the same command" if args.command == "sweep" else "continue with --resume"
        print(f"iu {args.command}: interrupted (the last checkpoints are kept; {again})", file=sys.stderr)
        return 130


def _dispatch(args: argparse.Namespace, agent_fields, train_fields) -> int:
    if args.command == "tasks":
        return _cmd_tasks(args)
    if args.command == "train":
        return _cmd_train(args, agent_fields, train_fields)
    if args.command == "eval":
        return _cmd_eval(args)
    if args.command == "video":
        return _cmd_video(args)
    if args.command == "sweep":
        from iu.experiments import sweep

        return sweep.main(args)
    if args.command == "plot":
        from iu.experiments import plots

        return plots.main(args)
    raise ValueError(f"unknown command {args.command}")
    parser.error(f"unknown command {args.command}")
    return 2


if __name__ == "__main__":
    sys.exit(main())

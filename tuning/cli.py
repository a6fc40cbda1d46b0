"""``tune-gains``: tune the hierarchical LQR weights over friction scenarios.

With no arguments it runs the embedded default: the default plant (docs/design.md#D8), the
paper's Fig. 5 weights as the starting point, 32 training scenarios (a dry-to-icy Monte Carlo
mixture with the named scenarios mixed in), Adam for 150 steps (about a minute on 2 CPU cores),
then an exact evaluation on 256 held-out scenarios of the paper's Fig. 4 and Fig. 5 weights and
the tuned ones. Outputs go to ``--out`` (default ``results/tune-gains``).

Exit codes: 0 done, every hard requirement met on the held-out evaluation; 3 done, but a hard
requirement is not met (every output is still written; ``requirements.json`` says which);
4 done, but the ``--export`` asked for was refused (the sampled loop is unstable at
``[export] control_rate_hz``; the message names the lowest stable rate); 2 bad arguments,
config or output directory (nothing written); 130 interrupted (a checkpoint
was written: continue with ``--resume DIR``).

``--out`` is protected: a directory that is not empty is used only if an earlier ``tune-gains``
wrote it (the marker file ``.tune-gains``), and one that holds an earlier run's outputs is
replaced only with ``--force`` (``--resume DIR`` continues it instead).

On several processes or hosts (docs/design.md#D18) every process runs the same ``tune-gains``
command with ``--coordinator HOST:PORT --num-processes N --process-id K`` (or the environment
of :mod:`jglocal.distributed`: ``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``,
``JAX_PROCESS_ID``, or a SLURM / Open MPI launch with several tasks); the training scenarios
are sharded over every device of every process, ``--out`` must be the same (shared) directory
for all, and only process 0 checks and writes it and prints; every process returns the same
exit code.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from jglocal import distributed, runtime
from tuning import objectives, requirements

DEFAULT_OUT = Path("results/tune-gains")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="tune-gains",
        description="Tune the glocal (hierarchical LQR) weights Q_i, R_i, r_g, r_pg over "
        "friction scenarios by gradient descent on smooth step-metric surrogates.",
        epilog="Config files are TOML with sections [weights], [scenarios], [objective], "
        "[optimizer]; see the README. Command-line flags override the file.",
    )
    p.add_argument("--config", type=Path, help="TOML config file (all options)")
    p.add_argument("--steps", type=int, help="optimizer steps (overrides the config)")
    p.add_argument("--scenarios", type=int, help="training scenarios (overrides the config)")
    p.add_argument("--heldout", type=int, help="held-out evaluation scenarios")
    p.add_argument("--seed", type=int, help="seed of the training scenarios")
    p.add_argument("--starts", type=int, help="independent optimizer starts (the first from "
                   "the initial weights, the others from seeded perturbations)")
    p.add_argument("--objective", choices=objectives.names(),
                   help="objective kind: section5 (the paper's wheel responses, default) or "
                   "vehicle (a closed-loop maneuver of the whole vehicle, section [vehicle])")
    p.add_argument("--out", type=Path, help=f"output directory (default {DEFAULT_OUT})")
    p.add_argument("--resume", type=Path, metavar="DIR",
                   help="continue the run whose checkpoint is in DIR (its config is used; "
                   "--steps may extend it); outputs go to DIR")
    p.add_argument("--force", action="store_true",
                   help="let --out replace an earlier tune-gains run's outputs and checkpoint")
    p.add_argument("--print-config", action="store_true",
                   help="print the full config (the embedded default, or --config with the "
                   "flags applied) as TOML and exit")
    p.add_argument("--export", action="append", choices=("c", "npz"), default=[],
                   help="also write the tuned lower layer as a C header (controller.h) or an "
                   "npz (controller.npz), at [export] control_rate_hz over [export] "
                   "wheel_speeds; repeat for both (gains.json always holds it)")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.add_argument("--cpu-devices", type=_cpu_devices, default="auto", metavar="N|auto",
                   help="split the CPU into N JAX devices, the training scenarios sharded over "
                   "them (default auto: one per usable core, unless XLA_FLAGS or "
                   "jax_num_cpu_devices asks for a count; 1: one device). Only where the CPU "
                   "runs JAX: a GPU stays the default device")
    p.add_argument("--compile-cache", metavar="DIR|off",
                   help="keep compiled programs in DIR, so that a second run with the same "
                   f"shapes skips most of its compilation (default ${runtime.COMPILE_CACHE_ENV}"
                   ", else ~/.cache/jglocal/xla; off: none; JAX_COMPILATION_CACHE_DIR, if "
                   "set, wins)")
    distributed.add_arguments(p)
    return p


MARKER = ".tune-gains"  # written first into every output directory of a run


def _cpu_devices(text: str):
    try:
        return runtime.parse_cpu_devices(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def check_out_dir(out: Path, *, resume: bool, force: bool) -> None:
    """Refuse (``ConfigError``) an ``--out`` that would lose somebody's files: a non-empty
    directory that tune-gains did not write, or an earlier run's outputs without ``--force``."""
    from tuning.config import ConfigError
    from tuning.io import CHECKPOINT

    if resume or not out.exists():
        return
    if not out.is_dir():
        raise ConfigError(f"--out {out} exists and is not a directory")
    entries = sorted(p.name for p in out.iterdir())
    if set(entries) <= {MARKER, "config.toml"}:  # empty, or a run that died before its outputs
        return
    if MARKER not in entries:
        raise ConfigError(f"--out {out} is not empty ({len(entries)} entries, e.g. "
                          f"{entries[0]!r}) and was not written by tune-gains; choose another "
                          "directory")
    if not force:
        what = "a checkpoint" if CHECKPOINT in entries else "outputs"
        raise ConfigError(f"--out {out} holds {what} of an earlier tune-gains run; continue it "
                          f"with --resume {out}, choose another directory, or pass --force to "
                          "replace it")


def resolve_config(args):
    """The run's config from the file/checkpoint and flags; raises ConfigError."""
    from tuning.config import (
        ConfigError,
        TunerConfig,
        config_from_dict,
        config_to_dict,
        load_config,
    )
    from tuning.io import read_checkpoint_config

    if args.resume is not None:
        if args.config is not None:
            raise ConfigError("--resume uses the checkpoint's config; do not pass --config")
        for flag in ("scenarios", "seed", "heldout", "objective", "starts"):
            if getattr(args, flag) is not None:
                raise ConfigError(f"--{flag} cannot change on --resume (the run must stay the "
                                  "same run); only --steps may extend it")
        try:
            cfg = read_checkpoint_config(args.resume)
        except FileNotFoundError as err:
            raise ConfigError(f"--resume: no checkpoint in {args.resume}") from err
    else:
        cfg = load_config(args.config) if args.config is not None else TunerConfig()
    data = config_to_dict(cfg)
    if args.steps is not None:
        data["steps"] = args.steps
    if args.seed is not None:
        data["seed"] = args.seed
    if args.starts is not None:
        data["starts"] = args.starts
    if args.objective is not None:
        data["objective_kind"] = args.objective
    if args.scenarios is not None:
        data["scenarios"]["count"] = args.scenarios
    if args.heldout is not None:
        data["scenarios"]["heldout"] = args.heldout
    try:
        return config_from_dict(data)
    except ConfigError as err:
        # Name the flag when a flag supplied the value.
        raise ConfigError(str(err).replace("scenarios.count", "--scenarios / scenarios.count")
                          ) from None


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # float64, the XLA CPU workarounds, one CPU device per core (D18) and the compile cache,
    # before any computation; called from a running session, the session's devices are kept
    runtime.configure(cpu_devices=args.cpu_devices,
                      compile_cache=runtime.default_compile_cache(args.compile_cache))
    runtime.plain_warnings()

    from tuning.config import ConfigError

    out = Path(args.resume if args.resume is not None else (args.out or DEFAULT_OUT))
    try:
        if not args.print_config:  # a cluster, if one is asked for (D18), before any JAX
            distributed.join_from_args(args)  # computation (reading a config may run one)
        cfg = resolve_config(args)
        if args.print_config:
            from tuning.config import dumps_toml

            print(dumps_toml(cfg), end="")
            return 0
    except (ConfigError, distributed.ClusterError) as err:
        print(f"tune-gains: error: {err}", file=sys.stderr)
        return 2
    refused = None
    if distributed.is_main():  # only process 0 checks (and later writes) --out
        try:
            check_out_dir(out, resume=args.resume is not None, force=args.force)
        except ConfigError as err:
            refused = str(err)
    if _agree(refused is not None):
        print(f"tune-gains: error: {refused or 'process 0 refused --out ' + str(out)}",
              file=sys.stderr)
        return 2
    return run(cfg, out, resume=args.resume is not None, quiet=args.quiet,
               exports=tuple(dict.fromkeys(args.export)))


def _agree(flag: bool) -> bool:
    """Process 0's ``flag`` on every process (itself on one process): all of a cluster's
    processes stop, or none."""
    import jax

    if jax.process_count() == 1:
        return flag
    import numpy as np
    from jax.experimental import multihost_utils

    return bool(multihost_utils.broadcast_one_to_all(np.int32(flag)))


def run(cfg, out: Path, *, resume: bool = False, quiet: bool = False, callback=None,
        exports: tuple[str, ...] = ()) -> int:
    """Build, fit, evaluate and write every output to ``out``; returns the exit code. On a
    cluster every process calls it; only process 0 writes and prints (D18)."""
    import jax

    from tuning.config import dumps_toml
    from tuning.io import atomic_write_text
    from tuning.train import Interrupted, fit

    main = distributed.is_main()

    def say(msg):
        if not quiet and main:
            print(msg, file=sys.stderr, flush=True)

    if main:
        out.mkdir(parents=True, exist_ok=True)
        if not resume:  # --force (or an empty directory): a fresh run keeps no old checkpoint
            from tuning.io import CHECKPOINT

            for old in [out / CHECKPOINT, *out.glob(f"start*/{CHECKPOINT}")]:
                old.unlink(missing_ok=True)
        atomic_write_text(out / MARKER, "This directory was written by tune-gains.\n")
        atomic_write_text(out / "config.toml", dumps_toml(cfg))
    from tuning.scenarios import training_devices

    hosts = f" on {jax.process_count()} processes" if jax.process_count() > 1 else ""
    used, have = len(training_devices(cfg.scenarios.count)), len(jax.devices())
    say(f"tune-gains: {cfg.objective_kind} objective, {cfg.scenarios.count} scenarios, "
        f"{cfg.steps} steps, seed {cfg.seed}, {used if used == have else f'{used} of {have}'} "
        f"{jax.devices()[0].platform} device(s){hosts} -> {out}")
    t0 = time.perf_counter()
    objective = objectives.build(cfg)
    try:
        result = fit(cfg, objective, out, resume=resume, progress=not quiet and main,
                     callback=callback)
    except Interrupted as stop:
        say(f"\ntune-gains: interrupted at step {stop.result.steps_done}; checkpoint in {out}. "
            f"Continue with: tune-gains --resume {out}")
        return 130
    except KeyboardInterrupt:  # before the first step (compiling, measuring the guards)
        say(f"\ntune-gains: interrupted before the first step; nothing to resume in {out}")
        return 130
    say(f"tune-gains: {result.steps_done} steps in {time.perf_counter() - t0:.1f} s (compile "
        f"{result.compile_s:.1f} s), best training loss {result.best_loss:.4g}"
        + (", stopped early on a plateau" if result.stopped_early else "")
        + (f", {result.skipped} non-finite steps skipped" if result.skipped else ""))
    evaluation = objective.evaluate(result, say)
    judgement = requirements.judge(objective, result, evaluation, say)
    result, evaluation = judgement.result, judgement.evaluation
    from tuning import report

    schedule, refused = report.export_controller(objective.problem,
                                                 evaluation.weights["tuned"])
    evaluation.extra["controller"] = (schedule.to_dict() if schedule is not None
                                      else {"error": refused})
    code = 3 if not judgement.verdict.all_hard_met else (
        4 if (exports and schedule is None) else 0)
    if not main:  # the same verdict as process 0's, which writes and prints it
        return code
    written = objective.report(out, result, evaluation)
    written += requirements.write_verdict(out, judgement)
    if schedule is not None:
        written += report.write_exports(out, schedule, exports)
        k = int(schedule.min_stable_rate_hz.argmax())
        say(f"tune-gains: controller exported at {schedule.control_rate_hz:g} Hz over wheel "
            f"speeds {', '.join(f'{w:g}' for w in schedule.wheel_speeds)} rad/s; the sampled "
            f"loop is stable there, {schedule.control_rate_hz / schedule.min_stable_rate_hz[k]:.3g}"
            f"x above its lowest stable rate ({schedule.min_stable_rate_hz[k]:.4g} Hz at "
            f"{schedule.wheel_speeds[k]:g} rad/s)")
    else:
        print(f"tune-gains: no controller exported: {refused}", file=sys.stderr)
    if not quiet:
        print(evaluation.table)
        print()
        print(requirements.format_verdict(judgement.verdict))
    print(f"tune-gains: {requirements.summary_line(judgement.verdict)}", file=sys.stderr)
    say(f"tune-gains: wrote {', '.join(written)} to {out} "
        f"({time.perf_counter() - t0:.1f} s in all)")
    return code


if __name__ == "__main__":
    sys.exit(main())

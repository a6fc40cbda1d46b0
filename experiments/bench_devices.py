"""One CPU device per core against one device: the tuner's step, both in one run.

What ``tune-gains --cpu-devices auto`` (its default) is worth on this machine
(docs/design.md#D18 "One CPU device per core"). The process splits the CPU into ``--devices``
JAX devices (default: one per usable core) before JAX starts, builds the tuner's step for the
objective's default config (``--objective``: ``vehicle`` or ``section5``), and compiles it
twice: for the training scenarios on device 0 alone, and sharded over the devices that divide
the scenario count (:func:`tuning.scenarios.training_devices`), as ``tune-gains`` runs it. The
two are then called alternately (``experiments/common.median_times``: this machine's speed
drifts within minutes), and the script prints the median step of each, their ratio, the loss
of each (equal to rounding: the sharded program sums in another order) and the process CPU
time per wall second of each (how much of the machine each program keeps busy). A
one-device program in this process runs with the pool ``runtime.configure`` widens for several
devices; D18 measured that it costs nothing.

Usage::

    python3 experiments/bench_devices.py --out results/bench [--objective vehicle]
        [--devices N] [--repeats 7] [--scenarios 32]

Writes ``bench_devices.json`` to ``--out``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402

from jglocal import runtime  # noqa: E402


def build_parser():
    p = common.parser(__doc__, "3 repeats and 8 scenarios of the Section V objective")
    p.add_argument("--objective", choices=("vehicle", "section5"), default="vehicle")
    p.add_argument("--devices", type=runtime.parse_cpu_devices, default="auto",
                   help="CPU devices to split into (default auto: one per usable core)")
    p.add_argument("--repeats", type=int, default=7, help="alternating calls of each step")
    p.add_argument("--scenarios", type=int, default=None,
                   help="training scenarios (default: the config's, 32)")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.quick:
        args.objective, args.repeats, args.scenarios = "section5", 3, 8
    if args.repeats < 1 or (args.scenarios is not None and args.scenarios < 1):
        print("bench_devices: --repeats and --scenarios must be positive", file=sys.stderr)
        return 2
    runtime.configure(cpu_devices=args.devices)

    import jax
    import numpy as np

    from tuning import objectives
    from tuning.config import TunerConfig, config_from_dict, config_to_dict
    from tuning.scenarios import training_devices
    from tuning.train import init_state, make_optimizer, make_step

    data = config_to_dict(TunerConfig())
    data["objective_kind"] = args.objective
    if args.scenarios is not None:
        data["scenarios"]["count"] = args.scenarios
    cfg = config_from_dict(data)
    objective = objectives.build(cfg)
    problem = objective.problem
    optimizer = make_optimizer(cfg.optimizer, cfg.steps)
    state = init_state(problem.initial_params, optimizer,
                       np.full(len(problem.requirements), np.inf))
    used = training_devices(cfg.scenarios.count)
    print(f"{len(jax.devices())} {jax.devices()[0].platform} device(s), "
          f"{cfg.scenarios.count} {args.objective} scenarios sharded over {len(used)}",
          flush=True)
    if len(used) < 2:
        print("bench_devices: nothing to compare: the scenarios run on one device (pass "
              "--devices 2 or more, and a scenario count they divide)", file=sys.stderr)
        return 2
    host = jax.tree_util.tree_map(np.asarray, problem.training)
    batches = {"one device": jax.device_put(host, jax.devices()[0]),
               f"{len(used)} devices": problem.training}
    steps, compile_s, loss = {}, {}, {}
    for name, batch in batches.items():
        step = make_step(objective, optimizer)  # a jit of its own per placement
        t0 = time.perf_counter()
        _, metrics = step(state, batch)
        loss[name] = float(metrics.loss)
        compile_s[name] = time.perf_counter() - t0
        steps[name] = (step, batch)
    cpu = {name: [] for name in steps}

    def timed(name):
        step, batch = steps[name]

        def call():
            c0 = time.process_time()
            out = jax.block_until_ready(step(state, batch))
            cpu[name].append(time.process_time() - c0)
            return out
        return call

    times = common.median_times({name: timed(name) for name in steps}, args.repeats)
    one, split = times["one device"], times[f"{len(used)} devices"]
    rows = [{"program": name, "step_s": times[name], "compile_s": compile_s[name],
             "loss": loss[name],
             "cpu_per_wall": float(np.median(cpu[name])) / times[name]} for name in steps]
    print(f"{'program':<12} {'step s':>8} {'compile s':>10} {'cpu/wall':>9} {'loss':>20}")
    for r in rows:
        print(f"{r['program']:<12} {r['step_s']:8.3f} {r['compile_s']:10.1f} "
              f"{r['cpu_per_wall']:9.2f} {r['loss']:20.16g}")
    rel = abs(loss["one device"] - loss[f"{len(used)} devices"]) / abs(loss["one device"])
    print(f"speed-up of {len(used)} devices: {one / split:.2f}x (medians of {args.repeats} "
          f"alternating calls); loss relative difference {rel:.1e}")
    out = common.write_json(Path(args.out) / "bench_devices.json", {
        "objective": args.objective, "scenarios": cfg.scenarios.count,
        "devices": len(jax.devices()), "sharded_over": len(used), "repeats": args.repeats,
        "rows": rows, "speedup": one / split, "loss_relative_difference": rel})
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

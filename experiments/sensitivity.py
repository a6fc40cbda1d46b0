"""Sensitivity of the Sec. V step-metric surrogates to each log-weight, at the paper's weights.

For the nominal plant and the Sec. V regulation (D7, :func:`jglocal.regulation.response`), the
12 surrogates ``m`` (:func:`jglocal.metrics.soft_step_info`: rise time, overshoot, settling time
of F_x and F_y, odd wheel 1 and even wheel 2) are differentiated with ONE ``jax.jacrev`` call
with respect to the 14 log-weights ``theta`` of :mod:`tuning.parametrize` (``sharing="paper"``,
``q_form="diag"``: log Q_odd diag (4), log Q_even diag (4), log R_odd, log R_even, log r_g1,
log r_g2, log r_pg1, log r_pg2), at the Fig. 4 and the Fig. 5 weights. Each row is divided by
its metric's value::

    S[i, j] = (d m_i / d theta_j) / m_i = d log m_i / d log w_j

i.e. the relative change of the metric per unit change of the log-weight (an elasticity: +1
means the metric grows in proportion to the weight).

The gradient is checked in the script on one column (``--fd-weight``, default the column with
the largest norm): a 5-point central difference of the surrogates with h = 1e-4 on the
log-weight must match jacrev, entry by entry in the normalized units of the matrix, within
``FD_TOLERANCE`` (absolute; the forward solve's ~1e-9 relative noise (D13) adds at
most ~1e-5 at this step; measured errors ~1e-6). The step is narrow on purpose: at low
temperature a surrogate follows the sample-to-sample shape of the interpolated metric, so its
local derivative differs from a secant over h = 1e-2 (fast odd-wheel F_x rise time at the
Fig. 4 weights: jacrev 0.80, secant 1.13, exact-metric secant 1.10 on the quick grid; 1.04 /
1.10 / 1.10 on the default grid). The JSON holds those h = 1e-2 secants of the surrogates and
of the EXACT metrics along the same column, for context.

The surrogate temperature defaults to 1e-3 (normalized response units), the value closest to
the exact metrics of those tried (1e-3 ... 5e-2): larger temperatures bias the surrogates, and
at the tuner's default 0.05 (anything above ~eps/4 for the 2 % settling band) the settling
surrogate saturates at the end of the record, so its row would read ~0. The JSON lists
surrogate and exact values side by side so this can be checked.

Writes to ``--out``: ``sensitivity_fig4.png``, ``sensitivity_fig5.png`` (heat maps),
``sensitivity.json`` (matrices, raw Jacobians, values, labels, FD check), ``sensitivity.csv``.

Usage::

    python experiments/sensitivity.py --out results/sensitivity [--quick]
"""

from __future__ import annotations

import csv
import sys
import time
from pathlib import Path

from jglocal import runtime

runtime.configure()  # float64 for the design and its gradients (D13)

import common  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.flatten_util import ravel_pytree  # noqa: E402

import jglocal  # noqa: E402
from jglocal import metrics  # noqa: E402
from jglocal import regulation as reg  # noqa: E402
from tuning.parametrize import WeightSpec, init_params, param_names, to_weights  # noqa: E402

PLANT_NOTE = "default plant (D8, assumed: m = 50 kg, r = 0.05 m, omega = 20 rad/s, dry concrete)"
METRIC_FIELDS = ("rise_time", "overshoot", "settling_time")
METRIC_SHORT = {"rise_time": "rise", "overshoot": "overshoot", "settling_time": "settling"}
FD_STEP = 1e-4  # the gradient check (5-point stencil)
SECANT_STEP = 1e-2  # the wider secants reported for context
FD_TOLERANCE = 1e-4  # largest |S_fd - S_jacrev| in the checked column (matrix units)


def row_labels() -> list[str]:
    """Row order of the matrix: wheel class, then signal, then metric."""
    return [f"{wheel} {signal} {METRIC_SHORT[f]}" for wheel in reg.REPORTED_WHEELS
            for signal in reg.SIGNALS for f in METRIC_FIELDS]


def make_metric_fn(plant, spec: WeightSpec, unravel, segments, temperature: float):
    """``theta: [14] -> (m: [12], (m, m_exact))``: surrogates in row order (seconds for times,
    % for overshoot) and, as aux, the same values again and the exact (interpolated) metrics of
    the same response (exact ones are not differentiated: they ride along for comparison)."""
    rows = jnp.asarray(list(reg.REPORTED_WHEELS.values()))

    def fn(theta):
        _, r = reg.response(plant, to_weights(unravel(theta), spec), segments)
        y, y_final = reg.force_signals(r)  # [T, N, 2], [N, 2]
        y, y_final = y[:, rows], y_final[rows]  # wheel 1 (odd), wheel 2 (even)
        soft = metrics.soft_step_info(r.t, y, 0.0, y_final, temperature=temperature)
        exact = metrics.step_info(r.t, jax.lax.stop_gradient(y), 0.0, y_final)

        def flat(m):  # [wheel, signal, metric] -> [12]
            return jnp.stack([getattr(m, f) for f in METRIC_FIELDS], axis=-1).reshape(-1)

        vals = flat(soft)
        return vals, (vals, flat(exact))

    return fn


def fd_column(values_at, theta, j: int, h: float) -> tuple[np.ndarray, np.ndarray]:
    """5-point central differences along coordinate ``j`` of both outputs of ``values_at:
    theta -> (surrogates [12], exact [12])``."""
    e = np.zeros(theta.shape[0])
    e[j] = h
    f = [values_at(theta + c * e) for c in (-2, -1, 1, 2)]
    return tuple(
        (np.asarray(f[0][k]) - 8 * np.asarray(f[1][k]) + 8 * np.asarray(f[2][k])
         - np.asarray(f[3][k])) / (12 * h)
        for k in range(2)
    )


def plot_heatmap(S: np.ndarray, rows: list[str], cols: list[str], title: str,
                 path: Path) -> None:
    vmax = float(np.nanmax(np.abs(S))) or 1.0
    fig, ax = common.pyplot().subplots(figsize=(15, 7.5), constrained_layout=True)
    im = ax.imshow(S, cmap="RdBu_r", vmin=-vmax, vmax=vmax, aspect="auto")
    for i in range(S.shape[0]):
        for j in range(S.shape[1]):
            v = S[i, j]
            ax.text(j, i, f"{v:.2g}" if abs(v) >= 1e-4 else "0", ha="center", va="center",
                    fontsize=7, color="white" if abs(v) > 0.6 * vmax else "black")
    ax.set_xticks(range(len(cols)), cols, rotation=45, ha="right", fontsize=8)
    ax.set_yticks(range(len(rows)), rows, fontsize=8)
    for k in (3, 6, 9):
        ax.axhline(k - 0.5, color="k", lw=0.6)
    for k in (4, 8, 10):
        ax.axvline(k - 0.5, color="k", lw=0.6)
    fig.colorbar(im, ax=ax, label="d log(metric) / d log(weight)")
    ax.set_title(title, fontsize=10)
    common.save_figure(fig, path)


def analyse(jac, weights, spec: WeightSpec, cols: list[str], rows: list[str],
            fd_weight: str | None) -> dict:
    """The relative sensitivity matrix at ``weights``, its finite-difference check on one
    column (``fd_weight``, default the column with the largest norm), the wider secants and
    the three largest entries of each row: the JSON record of one figure."""
    theta0, _ = ravel_pytree(init_params(weights, spec))
    J, (values, exact) = jac(theta0)
    J, values, exact = np.asarray(J), np.asarray(values), np.asarray(exact)
    with np.errstate(divide="ignore", invalid="ignore"):
        S = np.where(np.abs(values)[:, None] > 1e-12, J / values[:, None], np.nan)
    j = cols.index(fd_weight) if fd_weight else int(np.argmax(
        np.linalg.norm(np.nan_to_num(S), axis=0)))

    def values_at(theta):
        # The FD check reuses the compiled jacrev (its aux is the forward value): one compile
        # instead of two; the extra backward passes cost less than compiling a forward.
        return jac(theta)[1]

    theta_np = np.asarray(theta0)
    fd, _ = fd_column(values_at, theta_np, j, FD_STEP)
    secant, secant_exact = fd_column(values_at, theta_np, j, SECANT_STEP)
    fd_err = float(np.max(np.abs(fd / values - S[:, j])))
    top = {}
    for i, row in enumerate(rows):
        order = np.argsort(-np.abs(np.nan_to_num(S[i])))[:3]
        top[row] = [{"weight": cols[k], "sensitivity": float(S[i, k])} for k in order]
    return {
        "theta": theta_np.tolist(),
        "matrix": S.tolist(),
        "jacobian": J.tolist(),
        "surrogate_values": values.tolist(),
        "exact_values": exact.tolist(),
        "fd_check": {
            "weight": cols[j], "column": j, "step": FD_STEP, "stencil": "5-point",
            "jacrev": S[:, j].tolist(), "finite_difference": (fd / values).tolist(),
            "max_abs_error": fd_err, "tolerance": FD_TOLERANCE,
            "passed": bool(fd_err < FD_TOLERANCE),
            "units": "matrix units, d log m / d log w",
            "secant_step": SECANT_STEP,
            "surrogate_secant": (secant / values).tolist(),
            "exact_secant": (secant_exact / exact).tolist(),
        },
        "top3": top,
    }


def write_csv(path: Path, out: dict) -> None:
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["figure", "metric", *out["columns"]])
        for name, fig in out["figures"].items():
            for row, vals in zip(out["rows"], fig["matrix"], strict=True):
                writer.writerow([name, row, *vals])


def print_summary(out: dict) -> None:
    rows = out["rows"]
    print(f"Relative sensitivity d log(metric) / d log(weight), surrogate temperature "
          f"{out['temperature']:g}, {out['grid']} grid, {PLANT_NOTE}.")
    for name, fig in out["figures"].items():
        print(f"\n{name}: {'metric':22} {'surrogate':>10} {'exact':>10}   top 3 weights")
        for i, row in enumerate(rows):
            scale = 1e3 if "overshoot" not in row else 1.0
            tops = ", ".join(f"{t['weight']} {t['sensitivity']:+.3f}" for t in fig["top3"][row])
            print(f"      {row:22} {scale * fig['surrogate_values'][i]:10.3f} "
                  f"{scale * fig['exact_values'][i]:10.3f}   {tops}")
        chk = fig["fd_check"]
        gap = np.abs(np.subtract(chk["surrogate_secant"], chk["jacrev"]))
        gap_exact = np.abs(np.subtract(chk["exact_secant"], chk["jacrev"]))
        print(f"  FD check of column '{chk['weight']}' (h = {FD_STEP:g}): max |error| "
              f"{chk['max_abs_error']:.2e} ({'ok' if chk['passed'] else 'FAILED'}); largest gap "
              f"to the h = {SECANT_STEP:g} secant of the surrogates {np.max(gap):.3f}, of the "
              f"exact metrics {np.nanmax(gap_exact):.3f} "
              f"(row {rows[int(np.nanargmax(gap_exact))]})")


def main(argv=None) -> int:
    parser = common.parser(__doc__, "coarser time grid (seconds)")
    parser.add_argument("--temperature", type=float, default=1e-3,
                        help="surrogate temperature (normalized response units)")
    parser.add_argument("--fd-weight", default=None,
                        help="name of the weight whose column is checked by finite differences "
                        "(default: the column with the largest norm)")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    segments = reg.QUICK_GRID if args.quick else reg.DEFAULT_GRID
    plant = jglocal.default_plant()
    spec = WeightSpec(sharing="paper", q_form="diag", num_wheels=plant.num_wheels)
    cols = param_names(spec)
    rows = row_labels()
    if args.fd_weight is not None and args.fd_weight not in cols:
        parser.error(f"--fd-weight must be one of {cols}")

    # The metric function depends on theta only, so both figures share one compilation.
    _, unravel = ravel_pytree(init_params(jglocal.paper_weights("fig4"), spec))
    fn = make_metric_fn(plant, spec, unravel, segments, args.temperature)
    jac = jax.jit(jax.jacrev(fn, has_aux=True))

    out = {"plant": PLANT_NOTE, "grid": "quick" if args.quick else "default",
           "temperature": args.temperature, "rows": rows, "columns": cols,
           "units": "rise and settling in s, overshoot in %; matrix = (dm/dtheta) / m",
           "figures": {}}
    start = time.perf_counter()
    for name in ("fig4", "fig5"):
        out["figures"][name] = fig = analyse(jac, jglocal.paper_weights(name), spec, cols, rows,
                                             args.fd_weight)
        plot_heatmap(np.asarray(fig["matrix"], dtype=float), rows, cols,
                     f"{name} weights: relative sensitivity d log m / d log w of Sec. V "
                     f"surrogates (T = {args.temperature:g}), {PLANT_NOTE}",
                     args.out / f"sensitivity_{name}.png")
    elapsed = time.perf_counter() - start

    common.write_json(args.out / "sensitivity.json", out, allow_nan=True)
    write_csv(args.out / "sensitivity.csv", out)
    print_summary(out)
    print(f"(times in ms, overshoot in %) wrote {args.out} in {elapsed:.1f} s")
    failed = [n for n, f in out["figures"].items() if not f["fd_check"]["passed"]]
    if failed:
        print(f"finite-difference check failed for {failed}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Use the solvers on their own: smooth hand-made candidates, check them, refine the best.

Run: ``python examples/smooth_candidates.py [--out out/examples]``. Six candidates on a straight
two-lane road (keep the lane or change to the left one, at three speeds) are sampled as plain
geometry, so they are not kinematically consistent; a parked car blocks the ego's lane 45 m
ahead. The QP smoother makes them KS rollouts within the vehicle's bounds, the road corridor
and the keep-out; the collision check runs on the result; the NLP refiner (CasADi sqpmethod)
refines the usable collision-free one that gets farthest. Prints a line per candidate and writes
``smooth_candidates.png``. ``solvers/`` imports nothing from the planner, so this is all a user
needs to smooth the candidates of their own planner.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from solvers.collision import boxes_collide
from solvers.constraints import ConstraintSet, Corridor, JerkBounds, KeepOut
from solvers.dynamics import VehicleParams
from solvers.nlp_refiner import NLPRefiner
from solvers.qp_smoother import QPSmoother
from solvers.status import SolveStatus

DT = 0.1  # [s]
T = 30  # steps
LANE = 3.5  # [m]


def sampled_candidates(x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(6, T+1, 4)`` states and ``(6, T, 2)`` controls: lateral target {0, LANE} x speed factor
    {0.6, 0.8, 1.0}, a smooth lateral blend over 3 s; controls are only a rough guess."""
    t = np.arange(T + 1) * DT
    states, controls = [], []
    for lat in (0.0, LANE):
        for f in (0.6, 0.8, 1.0):
            v = x0[3] * (1.0 + (f - 1.0) * np.minimum(t / 2.0, 1.0))
            x = x0[0] + np.concatenate(([0.0], np.cumsum(v[:-1] * DT)))
            blend = 0.5 - 0.5 * np.cos(np.pi * np.minimum(t / 3.0, 1.0))
            y = x0[1] + lat * blend
            yaw = np.arctan2(np.gradient(y), np.gradient(x))
            states.append(np.stack((x, y, yaw, v), axis=-1))
            controls.append(np.stack((np.diff(v) / DT, np.zeros(T)), axis=-1))
    return np.array(states), np.array(controls)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/examples"), help="figure directory")
    args = ap.parse_args(argv)
    p = VehicleParams()  # BMW 320i, CommonRoad's vehicle 2
    x0 = np.array([0.0, 0.0, 0.0, 15.0])  # centre x, y [m], yaw [rad], v [m/s]
    ref_s, ref_c = sampled_candidates(x0)

    # the scene: two lanes (right edge -1.75 m, left edge 5.25 m around the right lane's
    # centre line), a parked car in the ego's lane
    line = np.array([[-20.0, 0.0], [300.0, 0.0]])
    car = np.zeros((T + 1, 1, 5))
    car[..., 0], car[..., 3], car[..., 4] = 45.0, 4.5, 1.8  # x, (y, yaw 0), length, width
    valid = np.ones((T + 1, 1), dtype=bool)
    cs = ConstraintSet.from_vehicle(p).with_(
        jerk=JerkBounds(-8.0, 8.0),
        corridor=Corridor(line, np.full(2, LANE + LANE / 2 - 0.9), np.full(2, -LANE / 2 + 0.9)),
        keep_out=KeepOut(car, valid, margin=0.3, ego_length=p.length, ego_width=p.width),
    )

    t0 = time.perf_counter()
    res = QPSmoother(p).smooth(x0, 0.0, ref_s, ref_c, DT, cs)
    t_smooth = time.perf_counter() - t0
    assert cs.keep_out is not None
    hit = boxes_collide(cs.keep_out.ego_boxes(res.states), car, valid).any(
        axis=(1, 2)
    )  # (K, T+1, M) -> (K,)
    viol = cs.max_violation(res.states, res.controls, DT)
    print(f"smoothed {ref_s.shape[0]} candidates in {t_smooth * 1e3:.1f} ms")
    for k in range(ref_s.shape[0]):
        print(
            f"  {k}: {SolveStatus(int(res.status[k])).name:10s} SQP {res.iterations[k]} "
            f"residual {res.dynamics_residual[k]:.1e}  largest violation {viol[k]:.1e}  "
            f"collides {bool(hit[k])}  end v {res.states[k, -1, 3]:.1f} m/s"
        )

    # refine the usable (SOLVED / INACCURATE) collision-free one that gets farthest
    usable = np.isin(res.status, (SolveStatus.SOLVED, SolveStatus.INACCURATE)) & ~hit
    best = int(np.flatnonzero(usable)[np.argmax(res.states[usable, -1, 0])])
    refiner = NLPRefiner(p)
    refiner.prepare(T, DT, cs)  # builds the CasADi NLP (a few 100 ms) ahead
    t0 = time.perf_counter()
    ref = refiner.refine(
        x0,
        0.0,
        ref_s[best : best + 1],
        ref_c[best : best + 1],
        DT,
        cs,
        warm=(res.states[best : best + 1], res.controls[best : best + 1]),
    )
    t_ref = time.perf_counter() - t0
    print(
        f"refined candidate {best}: {SolveStatus(int(ref.status[0])).name} in "
        f"{t_ref * 1e3:.1f} ms, {ref.iterations[0]} SQP iterations, largest violation "
        f"{cs.max_violation(ref.states, ref.controls, DT)[0]:.1e}, moved "
        f"{np.abs(ref.states[0, :, :2] - res.states[best, :, :2]).max():.3f} m"
    )

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 3.2))
    for y in (-LANE / 2, LANE / 2, 1.5 * LANE):
        ax.axhline(y, color="0.6", lw=1)
    ax.add_patch(plt.Rectangle((45.0 - 2.25, -0.9), 4.5, 1.8, color="0.3"))
    for k in range(ref_s.shape[0]):
        ax.plot(ref_s[k, :, 0], ref_s[k, :, 1], ":", color=f"C{k}", lw=1)
        ax.plot(
            res.states[k, :, 0],
            res.states[k, :, 1],
            "-",
            color=f"C{k}",
            lw=1.5,
            label=f"{k} {'collides' if hit[k] else SolveStatus(int(res.status[k])).name}",
        )
    ax.plot(ref.states[0, :, 0], ref.states[0, :, 1], "k--", lw=1, label=f"{best} refined")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("sampled (dotted) and smoothed (solid) candidates")
    ax.legend(fontsize=7, ncol=4, loc="upper left")
    fig.tight_layout()
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "smooth_candidates.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"figure: {path}")


if __name__ == "__main__":
    main()

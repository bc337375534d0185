"""The safety study: random starts x controllers x with and without the CBF filter, for
TurtleBot3 Burger and GRITSbot swarms of 6 and 20 among obstacles.

For every (robot, swarm size, controller, filter) group, ``--starts`` random starts (seeded
0, 1, ...; bodies never overlap at the start) run as one batch, and the table reports:
runs with a collision and the total contact events, the 5th percentile and the median of the
minimum clearance [m], the settle rate, the median settling time of the settled runs [s],
and the filter's infeasible steps (summed over runs and robots).

Run (about 30 min on 2 cores with 200 starts; ``--starts 50`` about 8 min); the README's
table assigns each robot its vertex from the start (``--assign start``) and starts every
robot inside the filter's safe set (``--clearance auto``)::

    python examples/studies/safety_study.py --starts 200 --assign start --clearance auto \
        --out out/safety_study

It writes ``safety_study.md`` (the table) and ``safety_study.json`` (every group's figures).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ROBOTS = {
    # preset: (scale of the scene [m], control period [s], RK4 plant sub-steps, duration [s])
    "turtlebot3_burger": (1.0, 0.05, 21, 40.0),  # 2.4 ms: the motor envelope's mode
    "gritsbot": (0.4, 0.03333333333333333, 4, 30.0),
}
CONTROLLERS = ("kinematic", "pd_gradient", "fl_nominal", "fuzzy_smc", "adaptive_fuzzy_hinf")
# each controller designed for the robot it drives (examples/studies/compare_turtlebot3.toml):
# limits = the robot's preset, the formation gradient bounded at its speed, and the integral
# (24) kept from winding up where the controller has one
DESIGNED = {
    "pd_gradient": {"gradient_limit": "auto"},
    "fl_nominal": {"gradient_limit": "auto", "anti_windup": True, "error_start": "zero"},
    "fuzzy_smc": {"gradient_limit": "auto"},
    "adaptive_fuzzy_hinf": {"gradient_limit": "auto", "anti_windup": True,
                            "saturation_aware": True, "error_start": "zero"},
}


def scenario(preset: str, n: int, controller: str, safety: bool, seed: int,
             form: str = "auto", swerve: float = 0.0, assign: str = "none",
             clearance: float | str = 0.0) -> dict:
    """The scenario table of one run (``form``: the filter's, ``auto`` picks ``sampled`` for
    these speed-limited wheels in the sampled loop; ``swerve``: its deadlock gain;
    ``assign``: ``formation.assign``, ``start`` to give each robot its target point from the
    start; ``clearance``: ``robots.random.clearance`` [m], the least gap of the draw, or
    ``auto``: 4 L + margin of the robot, which starts every robot inside the filter's safe
    set)."""
    from phalanx.config.safety import Safety
    from phalanx.model.robots import PRESETS
    from phalanx.studies.compare import BUILTIN_CONTROLLERS

    scale, dt, substeps, duration = ROBOTS[preset]
    if clearance == "auto":
        clearance = 4.0 * PRESETS[preset].L + Safety().margin
    duration *= 1.0 if n <= 6 else 2.0  # the larger polygon is farther to drive
    radius = scale * (1.0 if n <= 6 else 3.0)  # the polygon's circumradius: sides about 1 m x scale
    box = scale * (2.0 if n <= 6 else 4.0)
    ctrl = {k: v for k, v in BUILTIN_CONTROLLERS[controller].items() if not k.startswith("_")}
    ctrl.update(DESIGNED.get(controller, {}), limits=preset)
    return {
        "name": f"{preset}_{n}_{controller}_{'cbf' if safety else 'none'}_{seed}",
        "robots": {"count": n, "preset": preset,
                   "random": {"seed": seed, "x": [-box, box], "y": [-box, box],
                              "clearance": clearance}},
        "formation": {"shape": "polygon", "radius": radius, "assign": assign},
        "controller": ctrl,
        "actuators": {"wheels": True},
        "obstacles": [
            {"kind": "circle", "center": [0.0, 0.0], "radius": 0.3 * scale},
            {"kind": "polygon", "vertices": [[box * a, box * b] for a, b in
                                             ((0.55, -0.85), (0.8, -0.85), (0.8, -0.6))]},
        ],
        "arena": {"x": [-box - 1.5 * scale, box + 1.5 * scale],
                  "y": [-box - 1.5 * scale, box + 1.5 * scale]},
        "safety": ({"kind": "cbf", "form": form, "swerve": swerve} if safety
                   else {"kind": "none"}),
        "simulation": {"loop": "sampled", "dt": dt, "substeps": substeps,
                       "duration": duration, "record_every": 2},
        "outputs": {"plots": False, "report": False},
    }


def group(preset, n, controller, safety, starts, swerve=0.0, assign="none",
          clearance=0.0) -> dict:
    from phalanx.config.scenario import build, scenario_from_dict
    from phalanx.studies.batch import run_batch

    builts = [build(scenario_from_dict(scenario(preset, n, controller, safety, s,
                                                swerve=swerve, assign=assign,
                                                clearance=clearance)))
              for s in range(starts)]
    t0 = time.perf_counter()
    res = run_batch(builts)
    ms = res.metrics
    clear = np.array([m["min_clearance"] for m in ms], float)
    settled = [m["settling_time_s"] for m in ms if m["settling_time_s"] is not None
               and not m.get("diverged")]
    return {
        "robot": preset, "n": n, "controller": controller,
        "filter": ("none" if not safety else f"cbf, swerve {swerve:g}" if swerve else "cbf"),
        "assign": assign,
        "clearance": clearance,
        "runs": len(ms),
        "runs_with_collision": int(sum(m["collisions"] > 0 for m in ms)),
        "collisions": int(sum(m["collisions"] for m in ms)),
        "min_clearance_p5": float(np.nanpercentile(clear, 5)),
        "min_clearance_median": float(np.nanmedian(clear)),
        "settle_rate": len(settled) / len(ms),
        "settling_time_median_s": float(np.median(settled)) if settled else None,
        "diverged": int(sum(bool(m.get("diverged")) for m in ms)),
        "infeasible_steps": float(sum(m.get("safety_infeasible_steps") or 0 for m in ms)),
        "wall_s": time.perf_counter() - t0,
    }


def table(rows) -> str:
    head = ("| robot | N | controller | filter | runs with a collision | contacts | "
            "min clearance p5 / median [m] | settled | median settling [s] | infeasible steps |")
    out = [head, "|" + "---|" * 10]
    for r in rows:
        ts = "–" if r["settling_time_median_s"] is None else f"{r['settling_time_median_s']:.1f}"
        out.append(
            f"| {r['robot']} | {r['n']} | {r['controller']} | {r['filter']} | "
            f"{r['runs_with_collision']}/{r['runs']} | {r['collisions']} | "
            f"{r['min_clearance_p5']:.3f} / {r['min_clearance_median']:.3f} | "
            f"{100 * r['settle_rate']:.0f} % | {ts} | {r['infeasible_steps']:.0f} |")
    return "\n".join(out) + "\n"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--starts", type=int, default=200, help="random starts per group")
    ap.add_argument("--out", default="out/safety_study", help="output folder")
    ap.add_argument("--robots", default=",".join(ROBOTS), help="presets, comma-separated")
    ap.add_argument("--sizes", default="6,20", help="swarm sizes, comma-separated")
    ap.add_argument("--controllers", default=",".join(CONTROLLERS))
    ap.add_argument("--swerve", type=float, default=0.0,
                    help="the filter's deadlock gain ([safety] swerve; 0: off)")
    ap.add_argument("--filtered-only", action="store_true", help="only the rows with the filter")
    ap.add_argument("--assign", default="none", choices=("none", "start"),
                    help="formation.assign: 'start' gives each robot its target from the start")
    ap.add_argument("--clearance", default="0",
                    help="robots.random.clearance [m]: the least gap between bodies (and "
                         "obstacles, walls) at the start; 'auto': 4 L + margin of each "
                         "robot, which starts inside the filter's safe set")
    args = ap.parse_args(argv)
    if args.clearance != "auto":
        try:
            args.clearance = float(args.clearance)
        except ValueError:
            ap.error(f"--clearance {args.clearance}: give a gap in metres or 'auto'")
    import jax

    jax.config.update("jax_enable_x64", True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for n in (int(x) for x in args.sizes.split(",")):
        for preset in args.robots.split(","):
            for controller in args.controllers.split(","):
                for safety in ((True,) if args.filtered_only else (False, True)):
                    r = group(preset, n, controller, safety, args.starts, args.swerve,
                              args.assign, args.clearance)
                    rows.append(r)
                    print(table([r]).splitlines()[-1], flush=True)
                    (out / "safety_study.json").write_text(json.dumps(rows, indent=1))
    (out / "safety_study.md").write_text(table(rows))
    print(table(rows))


if __name__ == "__main__":
    main()

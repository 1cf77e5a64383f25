"""The paper's four observations (P1-P4) over preparation seeds, time steps and pore-pressure models.

For each preparation seed the 49 beads are deposited once (at the scene's dt, cached), and that packing
is shaken for the whole case from the same state at each time step and under each model (the closed
domain, N = 1, the scene's defaults otherwise); every run's summary.json lands in
OUT/<model>_seed<k>_dt<dt>/.  ``--table`` reads what is there and prints one row per run and the
mean and spread per (model, dt), the figures of docs/verification.md's robustness table:

    python benchmarks/seed_robustness.py --seeds 1 2 3 4 5 6 7 8 --out runs/robustness
    python benchmarks/seed_robustness.py --case 3d --seeds 1 --dts 1e-6 --out runs/robustness3d
    python benchmarks/seed_robustness.py --table --recompute --out runs/robustness

Columns: P1 corr(dp, table displacement) (< 0: p_ex higher on the side the table is displaced toward,
the paper's leading side), the phase lead of dp's fundamental over the displacement (+-180: in
antiphase, the leading side) and dp at 0.116 s (> 0: the -x side high, the paper's Fig. 1(b)); P2
corr(flow, dp) (> 0: the water flows away from the high side); P3 the time of the first excursion's
peak, excursions per second, the table periods (of 5) with one, their median decay time and the mean
p_ex left at the end over its peak; P4 beads ever out of the container; the largest |p_ex| of the run;
the packing's porosity.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from warpdem.scenes import seed_shaking, seed_shaking_3d

COLUMNS = (
    ("P1 corr d", lambda s: s["paper"]["P1_contrast"].get("corr_with_displacement")),
    ("P1 lead deg", lambda s: s["paper"]["P1_contrast"].get("phase_lead_deg")),
    ("dp(0.116) Pa", lambda s: s["paper"]["P1_contrast"].get("difference_at_Pa", {}).get("0.116")),
    ("P2 corr", lambda s: s["paper"]["P2_flow"].get("corr_flow_dp")),
    ("P3 first s", lambda s: (s["paper"]["P3_excursions"].get("peaks") or [{}])[0].get("peak_s")),
    ("P3 /s", lambda s: s["paper"]["P3_excursions"].get("per_second")),
    ("P3 periods", lambda s: s["paper"]["P3_excursions"].get("periods_with_excursions")),
    ("P3 decay ms", lambda s: _ms(s["paper"]["P3_excursions"].get("median_decay_s"))),
    ("P3 end/peak", lambda s: s["paper"]["P3_excursions"].get("mean_final_over_peak")),
    ("P4 out", lambda s: s["paper"]["P4_ejections"].get("count_ever")),
    ("max abs p_ex Pa", lambda s: abs(s["peak_p_ex_Pa"])),
    ("porosity", lambda s: s.get("packing_porosity")),
)


def _ms(v):
    return None if v is None else 1e3 * v


def run(args) -> None:
    module = seed_shaking if args.case == "slab" else seed_shaking_3d
    for seed in args.seeds:
        base = module.Params(seed=seed, duration=args.duration)
        scratch = args.out / f"deposit_seed{seed}"
        scratch.mkdir(parents=True, exist_ok=True)
        _, packing = seed_shaking.settled_packing(base, scratch, args.device, quiet=True)
        for model in args.models:
            for dt in args.dts:
                folder = args.out / f"{model}_seed{seed}_dt{dt:g}"
                if (folder / "summary.json").exists():
                    continue
                folder.mkdir(parents=True, exist_ok=True)
                p = module.Params(seed=seed, duration=args.duration, dt=dt, pore_pressure=model, packing=packing)
                try:
                    s = module.run(p, folder, args.device, quiet=True)
                except Exception as exc:  # a run that blows up is a result too
                    s = {"failed": f"{type(exc).__name__}: {exc}"}
                s.update(seed=seed, dt=dt, model=model)
                (folder / "summary.json").write_text(json.dumps(s, indent=1, default=str))
                print(f"done {folder.name}", flush=True)


def fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def table(args) -> None:
    rows = []
    module = seed_shaking if args.case == "slab" else seed_shaking_3d
    for path in sorted(args.out.glob("*_seed*_dt*/summary.json")):
        s = json.loads(path.read_text())
        if args.recompute and "failed" not in s:  # the P1-P4 figures again, from the run's files
            s["paper"] = seed_shaking.paper_claims(module.Params(duration=args.duration), path.parent)
        rows.append(s)
    head = "| model | dt [us] | seed | " + " | ".join(c for c, _ in COLUMNS) + " |"
    print(head)
    print("|" + "---|" * (3 + len(COLUMNS)))
    groups: dict = {}
    for s in sorted(rows, key=lambda s: (s["model"], s["dt"], s["seed"])):
        if "failed" in s:
            print(f"| {s['model']} | {1e6 * s['dt']:g} | {s['seed']} | failed: {s['failed'][:80]} |")
            continue
        vals = [f(s) for _, f in COLUMNS]
        groups.setdefault((s["model"], s["dt"]), []).append(vals)
        print(f"| {s['model']} | {1e6 * s['dt']:g} | {s['seed']} | " + " | ".join(fmt(v) for v in vals) + " |")
    print()
    print("| model | dt [us] | runs | " + " | ".join(c for c, _ in COLUMNS) + " |")
    print("|" + "---|" * (3 + len(COLUMNS)))
    for (model, dt), vals in sorted(groups.items()):
        cells = []
        for k, (name, _) in enumerate(COLUMNS):
            x = np.array([v[k] for v in vals if v[k] is not None], dtype=float)
            if len(x) > 1 and name.endswith("deg"):  # an angle: the circular mean and spread
                z = np.mean(np.exp(1j * np.radians(x)))
                spread = np.degrees(np.sqrt(-2.0 * np.log(max(abs(z), 1e-12))))
                cells.append(f"{np.degrees(np.angle(z)):.0f} ± {spread:.0f}")
            elif len(x) > 1:
                cells.append(f"{x.mean():.3g} ± {x.std(ddof=1):.2g}")
            else:
                cells.append(fmt(x[0]) if len(x) else "-")
        print(f"| {model} | {1e6 * dt:g} | {len(vals)} | " + " | ".join(cells) + " |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", choices=("slab", "3d"), default="slab")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(1, 9)))
    ap.add_argument("--dts", type=float, nargs="+", default=[5e-7, 1e-6, 2e-6])
    ap.add_argument("--models", nargs="+", default=["paper", "conservative"])
    ap.add_argument("--duration", type=float, default=1.0)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", type=Path, default=Path("runs/robustness"))
    ap.add_argument("--table", action="store_true")
    ap.add_argument("--recompute", action="store_true", help="with --table: P1-P4 again from each run's files")
    args = ap.parse_args()
    table(args) if args.table else run(args)


if __name__ == "__main__":
    main()

"""Contact detection on smooth indenters rendered with taxim: IoU per indenter x gel x size.

    python bench/contact_indenters.py                 # both gels, 120x160 and 480x640
    python bench/contact_indenters.py --per-kind 6 --sizes 120x160 --out results/ind.json
    python bench/contact_indenters.py --kinds sphere --fraction 0.01,0.04 --per-kind 6 \
        --sizes 120x160,240x320,480x640 --jpeg 90     # small spheres, JPEG-stored frames

Spheres 2-8 mm, cylinders 2-8 mm, flat punches 1-3 mm, contact 2-30% of the field, pressed
at least `indenters.MIN_DEPTH_MM` past the first touch, with
markers, noise, a brightness drift and an illumination gradient (`sim.indenters.scene`); each
frame is detected on its own noise floor with the default settings (or `--contact FILE`).
`--kinds` and `--fraction` pick the indenters and the contact range (a range below 2% counts
presses with true contact >= half its low end); `--jpeg`, `--gradient`, `--vignette` and
`--stale` add recording conditions, `--contrast` a sensor that shades more strongly than taxim's
calibration (`sim.indenters.Conditions`).

Each mean IoU (per kind, and `all` over every press) comes with its 95% bootstrap interval
over the presses (`<kind>_ci`, `intervals.mean_interval`), the number of presses it
holds (`<kind>_n`) and its verdict against the issue's target (`--target`, IoU 0.85): `meets`
when the interval lies at or above it, `misses` when below, `unresolved` otherwise.
"""

from __future__ import annotations

import argparse
import sys
import time

from tacmae_jax import intervals
from tacmae_jax.benchmark.report import row_line, write_json
from tacmae_jax.config import Config
from tacmae_jax.sim import indenters


def summarise(ious: dict[str, list[float]], false: list[float], target: float) -> dict:
    """Mean IoU per kind and over all presses, each with its interval, count and verdict
    against `target`; the largest fraction detected on a no-contact frame."""
    row: dict = {}
    for kind, values in [*ious.items(), ("all", [x for v in ious.values() for x in v])]:
        ci = intervals.mean_interval(values)
        row[kind] = round(ci["mean"], 3)
        row[f"{kind}_ci"] = [round(ci["lo"], 3), round(ci["hi"], 3)]
        row[f"{kind}_n"] = ci["n"]
        row[f"{kind}_vs_target"] = intervals.against_target(ci["lo"], ci["hi"], target)
    row["no_contact_max"] = max([0.0, *false])
    return row


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--per-kind", type=int, default=4, help="presses per indenter kind")
    p.add_argument("--sizes", default="120x160,480x640")
    p.add_argument("--seed", type=int, default=77)
    p.add_argument("--contact", default=None, help="calibration JSON (default: built-in)")
    p.add_argument("--kinds", default=",".join(indenters.KINDS), help="indenter kinds")
    p.add_argument("--fraction", default="0.02,0.3", help="true contact range (lo,hi)")
    p.add_argument("--jpeg", type=int, default=0, help="JPEG quality of frames (0: lossless)")
    p.add_argument("--gradient", type=float, default=1.0, help="x the illumination gradient")
    p.add_argument("--vignette", type=float, default=0.0, help="radial gain fall-off")
    p.add_argument("--stale", type=float, default=0.0, help="reference's own noise (x 1 grey)")
    p.add_argument("--contrast", type=float, default=1.0, help="x taxim's shading (a real sensor)")
    p.add_argument("--target", type=float, default=0.85, help="IoU the verdicts compare with")
    p.add_argument("--out", default=None, help="write the rows as JSON here")
    args = p.parse_args(argv)
    kinds = tuple(args.kinds.split(","))
    lo, hi = (float(v) for v in args.fraction.split(","))
    min_true = 0.02 if lo >= 0.02 else 0.5 * lo
    cond = indenters.Conditions(args.jpeg, args.gradient, args.vignette, args.stale, args.contrast)
    cfg = Config()
    if args.contact:
        from tacmae_jax.data.calibrate import with_contact

        cfg = with_contact(cfg, args.contact)
    rows = []
    for hw in [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]:
        for cal in ("gelsight", "gelsight_mini"):
            t = time.time()
            scene = indenters.scene(
                cal, hw, args.per_kind, args.seed, kinds=kinds, fractions=(lo, hi), cond=cond
            )
            ious, false = indenters.press_scores(*scene, cfg.data.contact, min_true=min_true)
            rows.append(
                {
                    "calibration": cal,
                    "size": f"{hw[0]}x{hw[1]}",
                    "contrast": args.contrast,
                    **summarise(ious, false, args.target),
                    "seconds": round(time.time() - t, 1),
                }
            )
            print(row_line(rows[-1]), flush=True)
    if args.out:
        write_json(args.out, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())

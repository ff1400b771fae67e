"""Learn the instrument model of program 1093 from some calibrators (the others held out).

Usage: ``PYTHONPATH=. .venv/bin/python benchmarks/real_instmodel.py [--data DIR]
[--filter F480M] [--train 015,018] [--mode mean|ints] [--seconds 900]``.

Fits :func:`ami3.forward.learn.learn_model` to the named observations' exposures of one
filter and writes ``benchmarks/_work/instmodel/<filter>_<obs>_instmodel.fits`` and its
figure (residuals with the ideal mask and with the model, parameter table). Prints the
training chi2_red both ways, the seconds per exposure (with ``uptime``'s load: the
machine is shared) and the parameters. Then evaluate on the held-out calibrators with
``benchmarks/real_null.py --instrument-model F480M=<that file>``.
"""

from __future__ import annotations

import argparse
import logging
import os
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
WORK = HERE / "_work" / "instmodel"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(HERE.parent.parent / "shared/data/jwst-1093"))
    ap.add_argument("--filter", default="F480M")
    ap.add_argument("--train", default="015,018", help="observations to train on")
    ap.add_argument("--mode", default="mean", choices=("mean", "ints"))
    ap.add_argument("--seconds", type=float, default=900.0, help="fit time limit")
    ap.add_argument("--radius", type=int, default=16)
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    from astropy.io import fits

    from ami3.forward.learn import learn_model, parameter_rows
    from ami3.plotting.instmodel import plot_instmodel

    obs = [o.strip() for o in args.train.split(",")]
    files = sorted(p for p in Path(args.data).glob("corr_jw01093*_calints.fits")
                   if p.name[12:15] in obs
                   and str(fits.getheader(p)["FILTER"]).strip() == args.filter)
    if not files:
        raise SystemExit(f"{args.data}: no {args.filter} exposures of observations {obs}")
    WORK.mkdir(parents=True, exist_ok=True)
    out = WORK / f"{args.filter.lower()}_{'_'.join(obs)}_{args.mode}_instmodel.fits"
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    r = learn_model(files, out, mode=args.mode, radius=args.radius,
                    max_seconds=args.seconds, overwrite=True)
    dt = time.perf_counter() - t0
    print(f"\n{out}\ntrained on {', '.join(p.name for p in files)}")
    print(f"training chi2_red: ideal mask (pupil phases fitted) {r.chi2_red_ideal:.4g}, "
          f"learned model {r.chi2_red_model:.4g}")
    print(f"{dt:.0f} s in all, {dt / len(files):.0f} s per exposure (load average "
          f"{load0:.1f} at the start, {os.getloadavg()[0]:.1f} at the end, 2 cores)")
    rows = parameter_rows(r.model)
    for name, val, unit in rows:
        print(f"  {name:12s} {val} {unit}")
    data, before, after, sigma = r.images[0]
    fig = plot_instmodel(data, before, after, sigma, rows, title=files[0].name,
                         chi2=(r.chi2_red_ideal, r.chi2_red_model))
    png = out.with_suffix(".png")
    fig.savefig(png, dpi=90)
    print(f"figure: {png}")


if __name__ == "__main__":
    main()

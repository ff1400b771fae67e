"""``ami3 instmodel CAL... -o X_instmodel.fits``: learn the instrument model from calibrators."""

from __future__ import annotations

import argparse

from ami3.cli import add_verbose
from ami3.errors import ConfigError


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``ami3 instmodel CALINTS... -o MODEL`` with ``sub``."""
    p = sub.add_parser(
        "instmodel", help="learn an instrument model (*_instmodel.fits) from calibrators",
        description="Fit the differentiable instrument model (mask as built, bandpass, pixel "
        "scale and rotation, jitter, pixel response, IPC, charge migration; pupil phases per "
        "exposure) to point-source calibrator calints of one filter, and write it with its "
        "training files and chi2. Use it with [steps.extract] method = \"fringe\", "
        "instrument_model = \"PATH\". Writes a figure (residuals before/after, parameters) "
        "next to it.")
    p.add_argument("calibrators", nargs="+", help="calibrator *_calints.fits (one filter)")
    p.add_argument("-o", "--output", required=True, help="model file to write")
    p.add_argument("--mode", choices=("mean", "ints"), default="mean",
                   help="fit each exposure's mean image (default) or every integration")
    p.add_argument("--seconds", type=float, default=0.0,
                   help="fit time limit, s (default 0: none; the fit stops after a fixed number "
                   "of evaluations, so the model does not depend on the machine's speed)")
    p.add_argument("--radius", type=int, default=16, help="pixels fitted around the star")
    p.add_argument("--overwrite", action="store_true", help="replace an existing model file")
    add_verbose(p)


def run(args: argparse.Namespace) -> int:
    """Learn the model from the calibrators, write it and its figure; returns 0."""
    from pathlib import Path

    from ami3.forward.learn import learn_model, parameter_rows
    from ami3.plotting.instmodel import plot_instmodel

    out = Path(args.output)
    if not out.name.endswith("_instmodel.fits"):
        raise ConfigError(f"{out}: an instrument model's name ends in _instmodel.fits")
    if args.seconds < 0 or args.radius < 4:
        raise ConfigError("--seconds must be >= 0 and --radius at least 4")
    r = learn_model(args.calibrators, out, mode=args.mode, radius=args.radius,
                    max_seconds=args.seconds or float("inf"), overwrite=args.overwrite)
    data, before, after, sigma = r.images[0]
    fig = plot_instmodel(data, before, after, sigma, parameter_rows(r.model),
                         title=Path(args.calibrators[0]).name,
                         chi2=(r.chi2_red_ideal, r.chi2_red_model))
    png = out.with_name(out.name.replace("_instmodel.fits", "_instmodel.png"))
    fig.savefig(png, dpi=90)
    print(f"{out}: chi2_red {r.chi2_red_ideal:.4g} (ideal mask) -> {r.chi2_red_model:.4g} "
          f"(model), {r.seconds:.0f} s; figure {png}")
    return 0

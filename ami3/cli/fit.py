"""``ami3 fit``: companion search on one or more OIFITS files (several files: a joint fit)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from ami3.errors import ConfigError


def add_parser(subparsers) -> None:
    """Register ``ami3 fit FILE.oifits ...`` and its search, MCMC and limits options."""
    p = subparsers.add_parser(
        "fit", help="fit a binary (companion) model to OIFITS files; several files: joint fit",
        description="Grid search + least squares for one companion (one position, one flux "
                    "ratio per file), significance, aliases, optional emcee posteriors and "
                    "3-sigma detection limits.")
    p.add_argument("files", nargs="+", metavar="FILE.oifits", help="OIFITS file(s), v1 or v2")
    p.add_argument("--output-dir", default=".", help="folder for the products (default .)")
    p.add_argument("--name", default=None,
                   help="stem of the products (default: the first file's stem)")
    p.add_argument("--observables", default="cp,v2",
                   help="comma-separated subset of cp,v2,ca (default cp,v2; ca = closure "
                        "amplitudes of OI_Q4, an alternative to v2)")
    p.add_argument("--mcmc", action="store_true", help="emcee posteriors and a corner plot")
    p.add_argument("--limits", action="store_true",
                   help="3-sigma detection limits (Absil and injection-recovery)")
    p.add_argument("--sep-range", nargs=2, type=float, metavar=("MIN", "MAX"), default=None,
                   help="search annulus in mas (default from lambda/B_max and the field)")
    p.add_argument("--step", type=float, default=None,
                   help="grid step in mas (default lambda_min / (2 B_max))")
    p.add_argument("--search-box", nargs=4, type=float, default=None,
                   metavar=("DRA1", "DRA2", "DDEC1", "DDEC2"),
                   help="search box in mas (overrides --sep-range)")
    p.add_argument("--v2-scale", choices=("auto", "on", "off"), default="auto",
                   help="fit a free V2 calibration factor per file (auto: on where the "
                        "primary is unresolved, i.e. aperture masking)")
    from ami3.cli import add_verbose

    add_verbose(p)


def _observables(text: str) -> frozenset[str]:
    from ami3.steps.fit import observables_problem, parse_observables

    problem = observables_problem(text)
    if problem:
        raise ConfigError(f"--observables: {problem}")
    return parse_observables(text)


def run(args: argparse.Namespace) -> int:
    """Fit a companion to the OIFITS files (jointly when several), print the headline and
    write the products to ``--output-dir``; returns 0."""
    from ami3.modelling import FitOptions, fit_companion, load_fitdata
    from ami3.modelling.fit import V2_SCALE_CHOICES
    from ami3.modelling.products import write_products
    from ami3.stpipe import product_stem

    obs = _observables(args.observables)
    if args.step is not None and args.step <= 0:
        raise ConfigError(f"--step {args.step}: must be > 0")
    if args.sep_range is not None and not 0 <= args.sep_range[0] < args.sep_range[1]:
        raise ConfigError(f"--sep-range {args.sep_range}: need 0 <= MIN < MAX")
    datas = [load_fitdata(f) for f in args.files]
    opts = FitOptions(observables=obs, sep_range=tuple(args.sep_range) if args.sep_range
                      else None, step=args.step,
                      box=tuple(args.search_box) if args.search_box else None,
                      mcmc=args.mcmc, limits=args.limits,
                      v2_scale=V2_SCALE_CHOICES[args.v2_scale])
    result = fit_companion(datas, opts)
    stem = args.name or product_stem(args.files[0])
    paths = write_products(result, Path(args.output_dir), stem)
    for line in headline(result):
        print(line)
    for p in paths:
        print(f"wrote {p}")
    return 0


def headline(result) -> list[str]:
    """The lines ``ami3 fit`` prints: the answer, or the ambiguity with every alternative
    position (then no significance is given to one position)."""
    from ami3.modelling.aliases import AMBIGUOUS_DCHI2, UNAMBIGUOUS_NSIGMA

    b = result.best
    scale = max(float(result.chi2_red), 1.0)
    scaled = f", delta chi2 scaled by chi2_red {scale:.2f}" if scale > 1 else ""
    fit = f"chi2_red {result.chi2_red:.3f} on {result.ndof} dof"
    alts = list(result.alternatives)
    if not result.ambiguous:
        lines = [f"companion: sep {b.sep_mas:.2f} +- {b.sep_err:.2f} mas, PA {b.pa_deg:.2f} "
                 f"+- {b.pa_err:.2f} deg, dmag {b.dmag[0]:.3f} +- {b.dmag_err[0]:.3f} "
                 f"(flux ratio {b.flux_ratio[0]:.5f}), {b.nsigma:.1f} sigma, {fit}"]
        if alts:
            a = min(alts, key=lambda a: a.dchi2_scaled)
            lines.append(f"  decided: {len(alts)} alternative position(s) (lattice "
                         f"equivalents, other minima) all >= {AMBIGUOUS_DCHI2:g} behind; "
                         f"the closest: sep {a.sep_pa[0]:.2f} mas, PA {a.sep_pa[1]:.1f} deg, "
                         f"delta chi2 {a.dchi2:.1f}{scaled}")
        return lines
    close = [a for a in alts if a.dchi2_scaled < AMBIGUOUS_DCHI2]
    why = (f"the companion signal is {b.nsigma:.1f} sigma, below {UNAMBIGUOUS_NSIGMA:g}"
           if b.nsigma < UNAMBIGUOUS_NSIGMA else
           f"{len(close)} other position(s) within delta chi2 {AMBIGUOUS_DCHI2:g}{scaled}")
    lines = [f"ambiguous: the data cannot decide the companion's position ({why}); "
             f"candidates, lowest chi2 first ({fit}):",
             f"  1: sep {b.sep_mas:.2f} mas, PA {b.pa_deg:.2f} deg, dmag {b.dmag[0]:.3f}, "
             f"delta chi2 0.0"]
    for k, a in enumerate(sorted(close or alts[:4], key=lambda a: a.chi2), start=2):
        kind = "lattice equivalent" if a.lattice else "other minimum"
        where = "" if a.in_search else ", outside the search range"
        lines.append(f"  {k}: sep {a.sep_pa[0]:.2f} mas, PA {a.sep_pa[1]:.2f} deg, dmag "
                     f"{-2.5 * math.log10(max(float(a.flux[0]), 1e-12)):.3f}, delta chi2 "
                     f"{a.dchi2:.1f} ({kind}{where})")
    lines.append("  fit several filters together (one position, one flux each) to decide")
    return lines

"""``ami3 plan``: photons and SUB80 integrations needed for a binary contrast."""

from __future__ import annotations

import argparse

from ami3.cli import add_verbose
from ami3.errors import ConfigError
from ami3.instrument.detector import TFRAME_SUB80


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``ami3 plan`` (a contrast or dmag goal, count rate, NGROUPS, filter)."""
    p = sub.add_parser(
        "plan", help="photons and integrations needed for a contrast (photon-noise floor)",
        description="Photons needed to reach a binary contrast from the closure-phase "
        "photon-noise relation sigma_CP = N_h / (N_p V) sqrt(1.5 N_p) (Ireland 2013; "
        "background and read noise neglected), with sigma_CP (rad) = 1-sigma contrast, "
        "and, given the source count rate, the number of SUB80 integrations. Real AMI data "
        "land 0.5-1 mag short of this floor (calibration systematics).")
    goal = p.add_mutually_exclusive_group(required=True)
    goal.add_argument("--contrast", type=float, help="flux ratio to detect, e.g. 1e-4")
    goal.add_argument("--dmag", type=float, help="magnitude difference to detect")
    p.add_argument("--sigma", type=float, default=1.0, metavar="N",
                   help="detection significance (default 1: the 1-sigma contrast)")
    p.add_argument("--rate", type=float, metavar="E_PER_S",
                   help="source count rate through the mask, e-/s")
    p.add_argument("--ngroups", type=int, default=5, help="groups per integration (default 5)")
    p.add_argument("--tframe", type=float, default=TFRAME_SUB80,
                   help=f"frame time, s (default SUB80 {TFRAME_SUB80})")
    p.add_argument("--filter", default="F480M",
                   help="filter for the brightest-pixel estimate (default F480M)")
    add_verbose(p)


def run(args: argparse.Namespace) -> int:
    """Print the photons and SUB80 integrations a contrast needs at the photon-noise floor,
    and whether the brightest pixel stays below its limit; returns 0."""
    from ami3.instrument import get_filter
    from ami3.simulate.planning import plan

    try:
        get_filter(args.filter)
        result = plan(contrast=args.contrast, dmag=args.dmag, n_sigma=args.sigma,
                      rate_e_s=args.rate, ngroups=args.ngroups, tframe=args.tframe,
                      filter_name=args.filter)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    r = result
    print(f"contrast        {r.contrast:.4g} (dmag {r.dmag:.2f}) at {r.n_sigma:g} sigma")
    print(f"sigma_CP needed {r.sigma_cp_deg:.4g} deg ({r.contrast / r.n_sigma:.4g} rad)")
    print(f"photons needed  {r.photons:.4g} (1.5 * 7^2 * sigma^2 / contrast^2)")
    if r.nints is None:
        print("integrations    give --rate E_PER_S for the number of SUB80 integrations")
        return 0
    tint = r.ngroups * r.tframe
    print(f"integrations    {r.nints} of NGROUPS={r.ngroups} x TFRAME={r.tframe:g} s "
          f"({tint:.4g} s) at {r.rate_e_s:.4g} e-/s")
    print(f"exposure time   {r.exposure_s:.4g} s")
    if r.peak_pixel_e is not None:
        flag = "OK" if r.peak_pixel_e <= r.peak_limit_e else "TOO BRIGHT: use fewer groups"
        print(f"brightest pixel {r.peak_pixel_e:.4g} e- per integration ({r.peak_fraction:.4f} "
              f"of the flux in {args.filter.upper()}; limit {r.peak_limit_e:.0f} e-): {flag}")
    return 0

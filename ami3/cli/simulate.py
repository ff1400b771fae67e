"""``ami3 simulate``: write simulated NIRISS AMI calints files with their truth."""

from __future__ import annotations

import argparse
import textwrap

from ami3.cli import add_verbose
from ami3.errors import ConfigError
from ami3.simulate.constants import (
    NIRISS_INTRAPIXEL_EDGE,
    NIRISS_IPC_DIAGONAL,
    NIRISS_IPC_EDGE,
    NIRISS_MIGRATION_STRENGTH,
)

#: flag -> SimParams field
_FLAGS = {
    "filter": "filter", "pupil": "pupil", "nints": "nints", "photons": "photons", "scene": "scene",
    "sep": "sep_mas", "pa": "pa_deg", "dmag": "dmag", "size": "size_mas", "roll": "roll_deg",
    "offset": "offset_px", "jitter": "jitter_px", "piston_rms": "piston_rms_nm",
    "visit_seed": "visit_seed", "bad_pixels": "bad_pixels", "hot_pixels": "hot_pixels",
    "cosmic_rays": "cosmic_rays", "seed": "seed", "ngroups": "ngroups",
    "flat_error": "flat_error", "flat_seed": "flat_seed", "pointing": "pointing_arcsec",
    "recentre": "recentre",
    "charge_migration": "charge_migration", "migration_strength": "migration_strength",
    "ipc": "ipc", "ipc_edge": "ipc_edge", "ipc_diagonal": "ipc_diagonal",
    "intrapixel": "intrapixel", "intrapixel_edge": "intrapixel_edge",
}

#: (flag, metavar or None for a switch, help) of the detector-physics options
_PHYSICS_FLAGS = (
    ("--charge-migration", None, "brighter-fatter charge migration up the ramp over NGROUPS"),
    ("--migration-strength", "S",
     f"fraction of new charge deflected at 30000 e- (default {NIRISS_MIGRATION_STRENGTH:g})"),
    ("--ipc", None, "3 x 3 inter-pixel capacitance"),
    ("--ipc-edge", "F", f"IPC to each edge neighbour (default {NIRISS_IPC_EDGE:g})"),
    ("--ipc-diagonal", "F", f"IPC to each corner (default {NIRISS_IPC_DIAGONAL:g})"),
    ("--intrapixel", None, "separable intra-pixel sensitivity"),
    ("--intrapixel-edge", "F",
     f"response loss at the pixel edges, relative to the centre (default "
     f"{NIRISS_INTRAPIXEL_EDGE:g})"),
)

#: --detector-physics switches these on (each at its default strength unless given).
_PHYSICS = ("charge_migration", "ipc", "intrapixel")
#: --detector-physics flat-field error rms unless --flat-error is given.
PHYSICS_FLAT_ERROR = 0.005

_EPILOG = """\
units: SCI/ERR in DN/s = electrons / GAIN / (NGROUPS * TFRAME) (GAIN, EFFINTTM, XPOSURE
in the SCI header); the star sits at pixel (40, 40) (0-based) plus --offset; --photons
counts the scene's photons per integration entering the mask. The TRUTH extension holds
every parameter, seed, source position and defect (ami3.simulate.read_truth reads it).
An existing output file is replaced.

configuration files (ami3 simulate CONFIG.toml [CONFIG2.toml ...]):
"""


def _config_help() -> str:
    """The file format of ``ami3.simulate.config``'s docstring, read from its source: importing
    the simulator (scipy and all) for ``ami3 --help`` would cost more than the rest."""
    import ast
    from pathlib import Path

    import ami3

    source = Path(ami3.__file__).parent / "simulate" / "config.py"
    doc = ast.get_docstring(ast.parse(source.read_text(encoding="utf-8")), clean=False)
    part = (doc or "").split("Format::", 1)[-1].strip("\n")
    block, _, rest = part.partition("\n\nKeys")
    return textwrap.dedent(block) + "\n\nKeys" + rest.replace(":class:", "").replace("``", "")


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``ami3 simulate`` (configuration files, or ``--out`` with scene flags)."""
    p = sub.add_parser(
        "simulate",
        help="simulate NIRISS AMI calints files (point, binary, extended; noise, defects)",
        description="Simulate a SUB80 NRM exposure (polychromatic MFT optics, sky placement "
        "by ROLL_REF/V3I_YANG/VPARITY, Poisson and read noise, bad pixels, cosmic rays) and "
        "write it as a calints file (PRIMARY, SCI, ERR, DQ, TRUTH). Either --out FILE with "
        "the flags below, or one or more TOML configuration files.",
        epilog=_EPILOG + _config_help(), formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("configs", nargs="*", metavar="CONFIG.toml",
                   help="configuration files with [[exposure]] tables (instead of --out)")
    p.add_argument("--out", metavar="FILE", help="output calints file")
    p.add_argument("--filter", help="F277W, F380M, F430M or F480M (default F480M)")
    p.add_argument("--pupil", type=str.upper, choices=["NRM", "CLEARP"],
                   help="NRM (the mask, default) or CLEARP (the full pupil, for kernel phase)")
    p.add_argument("--nints", type=int, help="integrations (default 50)")
    p.add_argument("--photons", type=float, help="scene photons per integration (default 1e7)")
    p.add_argument("--scene", choices=["point", "binary", "disk", "gaussian", "ring"],
                   help="scene kind (default point)")
    p.add_argument("--sep", type=float, metavar="MAS", help="binary separation, mas (default 200)")
    p.add_argument("--pa", type=float, metavar="DEG",
                   help="binary PA, deg east of north (default 45)")
    p.add_argument("--dmag", type=float, metavar="MAG", help="binary contrast, mag (default 3)")
    p.add_argument("--size", type=float, metavar="MAS",
                   help="disk/ring diameter or Gaussian FWHM, mas (default 40)")
    p.add_argument("--roll", type=float, metavar="DEG", help="ROLL_REF, deg (default 0)")
    p.add_argument("--offset", type=float, nargs=2, metavar=("DX", "DY"),
                   help="star offset from pixel (40, 40), pixels (default 0 0)")
    p.add_argument("--jitter", type=float, metavar="PX",
                   help="rms pointing jitter per integration, px (default 0)")
    p.add_argument("--piston-rms", type=float, metavar="NM",
                   help="static per-hole piston rms of the visit, nm "
                   "(plus 10 %% drift per exposure)")
    p.add_argument("--visit-seed", type=int, metavar="N",
                   help="seed of the visit's static wavefront and flat (default: --seed)")
    p.add_argument("--bad-pixels", type=int, metavar="N", help="DO_NOT_USE pixels (NaN)")
    p.add_argument("--hot-pixels", type=int, metavar="N", help="unflagged hot pixels")
    p.add_argument("--cosmic-rays", type=int, metavar="N", help="cosmic-ray hits flagged JUMP_DET")
    p.add_argument("--seed", type=int, metavar="N", help="exposure seed (default 0)")
    p.add_argument("--ngroups", type=int, metavar="N", help="groups per integration (default 5)")
    d = p.add_argument_group(
        "detector physics", "each off unless switched on; strengths default to NIRISS-like "
        "values (see ami3.simulate.SimParams)")
    d.add_argument("--detector-physics", action="store_true",
                   help="switch on charge migration, IPC and intra-pixel response, and a "
                   f"{PHYSICS_FLAT_ERROR:g} rms flat-field error unless --flat-error is given")
    for flag, metavar, text in _PHYSICS_FLAGS:
        if metavar is None:
            d.add_argument(flag, action="store_const", const=True, help=text)
        else:
            d.add_argument(flag, type=float, metavar=metavar, help=text)
    d.add_argument("--flat-error", type=float, metavar="RMS",
                   help="rms of the per-pixel flat-field error map (default 0)")
    d.add_argument("--flat-seed", type=int, metavar="N",
                   help="seed of the flat-field map, fixed on the detector (default: visit seed)")
    d.add_argument("--pointing", type=float, nargs=2, metavar=("X", "Y"),
                   help="pointing offset XOFFSET YOFFSET, arcsec: moves the star across the "
                   "detector (default 0 0)")
    d.add_argument("--recentre", action="store_const", const=True,
                   help="cut the cube around the star (the window follows the pointing's "
                   "whole pixels), as program 1093's cubes were")
    add_verbose(p)


def _params_from_flags(args: argparse.Namespace):
    from ami3.simulate import SimParams

    values = {field: getattr(args, flag) for flag, field in _FLAGS.items()
              if getattr(args, flag) is not None}
    if args.detector_physics:
        values.update({name: True for name in _PHYSICS})
        values.setdefault("flat_error", PHYSICS_FLAT_ERROR)
    return SimParams.from_mapping(values, source="ami3 simulate")


def run(args: argparse.Namespace) -> int:
    """Write simulated calints files (from CONFIG.toml files, or one from the flags) and print
    what each holds; returns 0."""
    from ami3.simulate import read_truth, run_config, simulate_exposure

    used = [f"--{flag.replace('_', '-')}" for flag in _FLAGS if getattr(args, flag) is not None]
    used += ["--detector-physics"] if args.detector_physics else []
    if args.configs:
        if args.out or used:
            extra = (["--out"] if args.out else []) + used
            raise ConfigError("give either CONFIG.toml files or --out with flags, not both "
                              f"(got {', '.join(extra)})")
        paths = run_config(args.configs, overwrite=True)
    elif args.out:
        paths = [simulate_exposure(_params_from_flags(args)).write(args.out, overwrite=True)]
    else:
        raise ConfigError("nothing to do: give --out FILE (with flags) or CONFIG.toml files")
    for path in paths:
        print(f"wrote {path}: {_describe(read_truth(path))}")
    return 0


def _describe(truth) -> str:
    p = truth.params
    text = f"{p.scene} {p.filter}, {p.nints} ints, {p.photons:.3g} photons/int"
    for s in truth.sources[1:]:
        text += f", companion {s.sep_mas:g} mas PA {s.pa_deg:g} dmag {s.dmag:g}"
    text += f", roll {p.roll_deg:g}, seed {p.seed}, visit seed {p.effective_visit_seed}"
    physics = [name for name, on in (("charge migration", p.charge_migration), ("IPC", p.ipc),
                                     ("intra-pixel", p.intrapixel),
                                     (f"flat {p.flat_error:g}", p.flat_error > 0)) if on]
    if physics:
        text += ", " + ", ".join(physics)
    if any(p.pointing_arcsec):
        text += f', pointing ({p.pointing_arcsec[0]:g}", {p.pointing_arcsec[1]:g}")'
    return text

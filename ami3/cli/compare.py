"""``ami3 compare PRODUCT REFERENCE``: are two products (or folders) the same within tolerance?"""

from __future__ import annotations

import argparse

from ami3.cli import add_verbose
from ami3.errors import ConfigError


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``ami3 compare PRODUCT REFERENCE`` (and its tolerances) with ``sub``."""
    p = sub.add_parser(
        "compare", help="compare two FITS/OIFITS products (or folders) within tolerances",
        description="Compare PRODUCT with REFERENCE table by table and column by column: "
        "observables and their errors by |difference| / error, correlations and "
        "z-scores by |difference| (--nsigma), other numbers by relative tolerance "
        "(--rtol), headers by a fixed list of keys. Folders are paired by "
        "product name. Exit status 0 when everything matches, 1 when not. "
        "--nsigma 0 --rtol 0 demands bit-identical data.")
    p.add_argument("product", help="product file or folder to check")
    p.add_argument("reference", help="reference file or folder")
    p.add_argument("--nsigma", type=float, default=1.0,
                   help="largest allowed |difference| of an observable or its error, in "
                   "units of the error; of a correlation or z-score (default 1.0)")
    p.add_argument("--rtol", type=float, default=1e-6,
                   help="relative tolerance for every other number (default 1e-6)")
    add_verbose(p)


def run(args: argparse.Namespace) -> int:
    """Compare the product (file or folder) with the reference and print the report; exit
    status 0 when every pair agrees within the tolerances, else 1."""
    from ami3.batch.compare import compare, format_report

    if args.nsigma < 0 or args.rtol < 0:
        raise ConfigError("--nsigma and --rtol must be 0 or more")
    comparisons = compare(args.product, args.reference, nsigma=args.nsigma, rtol=args.rtol)
    print(format_report(comparisons))
    return 0 if all(c.ok for c in comparisons) else 1

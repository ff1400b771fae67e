"""Compare two FITS/OIFITS products (or two folders of them) table by table, column by column.

Rules
-----
- HDUs are paired by EXTNAME and the first of INSNAME, CORRNAME, ARRNAME they have (then
  order of appearance); reports name them so, e.g. ``OI_T3[NIRISS_F380M]``.
  An HDU missing on either side is a difference.
- Observables, the columns of :data:`OBSERVABLE_ERRORS`, differ when
  ``|product - reference| > nsigma * error`` (error: the reference's error column; phases
  are compared modulo 360 deg). Their error columns are compared the same way, in units
  of themselves: an error bar may move by ``nsigma`` of itself.
- Numbers already in units of an error (:data:`SIGMA_UNIT_COLUMNS`: correlation
  coefficients cov_ij / (sigma_i sigma_j), z-scores) differ when ``|a - b| > nsigma``.
- Per-integration metrics of the frame-selection table (:data:`FRAME_METRICS`) differ
  when ``|a - b|`` exceeds both ``nsigma`` times the reference column's scatter over the
  integrations (the scale the frame selection judges them by) and the ``rtol`` rule.
- Every other numeric column or image differs where ``|a - b| > rtol * max(|a|, |b|)``;
  NaN must be NaN on both sides; integers, booleans and strings must be equal.
  ``--nsigma 0 --rtol 0`` asks for bit-identical data.
- Headers: only the keys of :data:`HEADER_KEYS` (and the ami3 step status cards
  ``S_*``) are compared, numbers by ``rtol``; DATE, checksums, version and provenance
  hashes are not, so products made at other times or by other ami3 versions compare.
- Folders: every ``*.fits``/``*.oifits`` of the reference folder is compared with the
  product folder's file of the same name (a missing one is a difference; extra products
  are listed but allowed).
"""

from __future__ import annotations

import fnmatch
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from astropy.io import fits

from ami3.errors import InputDataError

#: Observable column -> its error column (OIFITS v2 names; OI_Q4 is ami3's).
OBSERVABLE_ERRORS = {
    "VISAMP": "VISAMPERR", "VISPHI": "VISPHIERR", "VIS2DATA": "VIS2ERR",
    "T3AMP": "T3AMPERR", "T3PHI": "T3PHIERR", "Q4AMP": "Q4AMPERR", "Q4PHI": "Q4PHIERR",
    "FLUXDATA": "FLUXERR", "RVIS": "RVISERR", "IVIS": "IVISERR",
}
#: The error columns, compared in units of themselves.
ERROR_COLUMNS = frozenset(OBSERVABLE_ERRORS.values())
#: Columns (name patterns) whose numbers are in units of an error: compared by nsigma.
SIGMA_UNIT_COLUMNS = ("CORR", "*_Z")
#: Table EXTNAME -> its per-integration metrics, compared in units of their scatter.
FRAME_METRICS = {"AMI3_CLIP": ("FLUX", "FRINGE_POWER", "OFFSET")}
#: Columns holding angles in degrees (differences wrapped into [-180, 180)).
PHASE_COLUMNS = frozenset({"VISPHI", "T3PHI", "Q4PHI"})
#: Header keys that must agree (those absent from both sides are ignored).
HEADER_KEYS = (
    "EXTNAME", "EXTVER", "NAXIS", "NAXIS1", "NAXIS2", "NAXIS3", "BITPIX",
    "CONTENT", "TELESCOP", "INSTRUME", "INSMODE", "OBJECT", "FILTER", "PUPIL", "TARGNAME",
    "TARGPROP", "IS_PSF", "DATE-OBS", "MJD-OBS", "PROGRAM", "OBSERVTN",
    "OI_REVN", "INSNAME", "ARRNAME", "CORRNAME", "NDATA", "FRAME",
    "AMI3NFRM", "ORIGINX", "ORIGINY", "S_*",
)
#: Files a folder comparison looks at.
PRODUCT_GLOBS = ("*.fits", "*.oifits", "*.fits.gz")


@dataclass(frozen=True)
class Difference:
    """One disagreement: where (hdu, column or key), which rows, and what."""

    hdu: str
    column: str
    rows: tuple[int, ...]
    message: str

    def line(self) -> str:
        """One report line: ``hdu column rows [..]: message`` (at most ten rows shown)."""
        where = f"{self.hdu}" + (f" {self.column}" if self.column else "")
        rows = ""
        if self.rows:
            shown = ", ".join(map(str, self.rows[:10]))
            rows = f" rows [{shown}{', ...' if len(self.rows) > 10 else ''}]"
        return f"{where}{rows}: {self.message}"


@dataclass
class Comparison:
    """The outcome for one pair of files (``ok`` when no difference)."""

    product: Path
    reference: Path
    differences: list[Difference] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """True when the product and the reference show no difference."""
        return not self.differences

    def report(self) -> str:
        """The outcome as text: an OK/FAIL head line, then one line per difference and note."""
        head = f"{'OK  ' if self.ok else 'FAIL'} {self.product} vs {self.reference}"
        lines = [head] + [f"  {d.line()}" for d in self.differences]
        return "\n".join(lines + [f"  note: {n}" for n in self.notes])


@dataclass(frozen=True)
class Tolerance:
    """How far products may differ: ``nsigma`` (columns in units of an error) and ``rtol``
    (relative, every other number); both 0 ask for bit-identical data."""

    nsigma: float = 1.0
    rtol: float = 1e-6


def _hdu_keys(hdul: fits.HDUList) -> list[tuple[str, fits.hdu.base._BaseHDU]]:
    seen: dict[str, int] = {}
    out = []
    for i, hdu in enumerate(hdul):
        h = hdu.header
        name = "PRIMARY" if i == 0 else str(h.get("EXTNAME", f"HDU{i}"))
        tag = next((h[k] for k in ("INSNAME", "CORRNAME", "ARRNAME") if i and k in h), None)
        label = name if tag is None else f"{name}[{tag}]"
        seen[label] = seen.get(label, 0) + 1
        out.append((label if seen[label] == 1 else f"{label}#{seen[label]}", hdu))
    return out


def _close(a, b, rtol: float) -> np.ndarray:
    """Element-wise agreement of numbers within ``rtol`` (NaN matches NaN)."""
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype.kind in "iub" and b.dtype.kind in "iub":
        return a == b
    a, b = a.astype(np.float64), b.astype(np.float64)
    both_nan = np.isnan(a) & np.isnan(b)
    with np.errstate(invalid="ignore", over="ignore"):
        ok = (a == b) | (np.abs(a - b) <= rtol * np.maximum(np.abs(a), np.abs(b)))
    return ok | both_nan


def _bad_rows(ok: np.ndarray) -> tuple[int, ...]:
    ok = ok.reshape(ok.shape[0], -1).all(axis=1) if ok.ndim > 1 else ok
    return tuple(int(i) for i in np.flatnonzero(~ok))


def _compare_header(label: str, a: fits.Header, b: fits.Header, tol: Tolerance) -> list[Difference]:
    keys = [k for k in HEADER_KEYS if "*" not in k]
    patterns = [k for k in HEADER_KEYS if "*" in k]
    keys += sorted({k for k in (*a.keys(), *b.keys())
                    if any(fnmatch.fnmatchcase(k, p) for p in patterns)})
    out = []
    for key in dict.fromkeys(keys):
        if key not in a and key not in b:
            continue
        va, vb = a.get(key), b.get(key)
        if key not in a or key not in b:
            out.append(Difference(label, key, (), f"header key only in the "
                                  f"{'reference' if key in b else 'product'}"))
        elif isinstance(va, (int, float)) and isinstance(vb, (int, float)) \
                and not isinstance(va, bool) and not isinstance(vb, bool):
            if not _close(va, vb, tol.rtol):
                out.append(Difference(label, key, (), f"header {va!r} != {vb!r}"))
        elif va != vb:
            out.append(Difference(label, key, (), f"header {va!r} != {vb!r}"))
    return out


def _scaled(label, name, a, b, scale, tol: Tolerance, *, phase: bool = False,
            ok_also: np.ndarray | None = None) -> Difference | None:
    """Rows where ``|a - b| > nsigma * scale`` (and not ``ok_also``); phases modulo 360."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    scale = np.asarray(scale, dtype=np.float64)
    d = a - b
    if phase:
        with np.errstate(invalid="ignore"):  # wrap only where needed: keeps tiny differences
            d = np.where(np.abs(d) > 180.0, (d + 180.0) % 360.0 - 180.0, d)
    both_nan = np.isnan(a) & np.isnan(b)
    with np.errstate(invalid="ignore"):
        ok = (a == b) | (np.abs(d) <= tol.nsigma * np.abs(scale)) | both_nan
    if ok_also is not None:
        ok |= ok_also
    rows = _bad_rows(ok)
    if not rows:
        return None
    with np.errstate(invalid="ignore", divide="ignore"):
        z = np.broadcast_to(np.abs(d) / np.abs(scale), ok.shape)
    worst = np.nanmax(np.where(ok, np.nan, z)) if np.isfinite(np.where(ok, np.nan, z)).any() \
        else np.inf
    return Difference(label, name, rows, f"{len(rows)} row(s) differ by more than "
                      f"{tol.nsigma:g} sigma (largest {worst:.3g} sigma)")


def _plain(label, name, a, b, tol: Tolerance) -> Difference | None:
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        return Difference(label, name, (), f"shape {a.shape} != {b.shape}")
    if a.dtype.kind in "SUO" or b.dtype.kind in "SUO":
        ok = np.char.rstrip(a.astype(str)) == np.char.rstrip(b.astype(str))
        what = "text differs"
    else:
        ok = _close(a, b, tol.rtol)
        what = f"values differ by more than rtol={tol.rtol:g}"
    if a.ndim == 0:
        return None if bool(ok) else Difference(label, name, (), what)
    rows = _bad_rows(ok)
    return Difference(label, name, rows, f"{len(rows)} row(s): {what}") if rows else None


def _compare_column(label: str, extname: str, name: str, a, b, ref_table,
                    tol: Tolerance) -> Difference | None:
    """One column by the rule of the module docstring that applies to it."""
    names = ref_table.columns.names
    numeric = np.asarray(a).dtype.kind in "fc" and np.asarray(b).dtype.kind in "fc"
    if np.shape(a) != np.shape(b) or not numeric:
        return _plain(label, name, a, b, tol)
    err = OBSERVABLE_ERRORS.get(name)
    if err in names:
        return _scaled(label, name, a, b, ref_table[err], tol, phase=name in PHASE_COLUMNS)
    if name in ERROR_COLUMNS:
        return _scaled(label, name, a, b, b, tol)
    if any(fnmatch.fnmatchcase(name, p) for p in SIGMA_UNIT_COLUMNS):
        return _scaled(label, name, a, b, 1.0, tol)
    if name in FRAME_METRICS.get(extname, ()) and len(b) > 1:
        scatter = np.nanstd(np.asarray(b, dtype=np.float64), axis=0)
        return _scaled(label, name, a, b, scatter, tol, ok_also=_close(a, b, tol.rtol))
    return _plain(label, name, a, b, tol)


def _compare_table(label: str, extname: str, a, b, tol: Tolerance) -> list[Difference]:
    names_a, names_b = list(a.columns.names), list(b.columns.names)
    out = [Difference(label, n, (), f"column only in the {side}")
           for n, side in [(n, "product") for n in names_a if n not in names_b]
           + [(n, "reference") for n in names_b if n not in names_a]]
    if len(a) != len(b):
        return out + [Difference(label, "", (), f"{len(a)} rows != {len(b)} rows")]
    for name in (n for n in names_a if n in names_b):
        diff = _compare_column(label, extname, name, a[name], b[name], b, tol)
        if diff is not None:
            out.append(diff)
    return out


def _compare_image(label: str, a, b, tol: Tolerance) -> list[Difference]:
    if a is None or b is None:
        one_sided = [Difference(label, "", (), "data only on one side")]
        return [] if a is None and b is None else one_sided
    if a.shape != b.shape:
        return [Difference(label, "", (), f"image shape {a.shape} != {b.shape}")]
    ok = _close(a, b, tol.rtol)
    if ok.all():
        return []
    bad = np.argwhere(~ok)
    where = ", ".join(str(tuple(int(i) for i in idx)) for idx in bad[:5])
    return [Difference(label, "", tuple(sorted({int(i[0]) for i in bad}))[:50],
                       f"{len(bad)} pixel(s) differ by more than rtol={tol.rtol:g}, "
                       f"e.g. at {where}")]


def _open(path: Path) -> fits.HDUList:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            hdul = fits.open(path, memmap=False)
            for hdu in hdul:
                _ = hdu.data
        return hdul
    except (OSError, ValueError, TypeError, IndexError) as exc:
        raise InputDataError(f"{path}: not a readable FITS file ({exc})") from None


def compare_files(product: str | Path, reference: str | Path, *, nsigma: float = 1.0,
                  rtol: float = 1e-6) -> Comparison:
    """Compare two FITS/OIFITS files; see the module docstring for the rules."""
    product, reference = Path(product), Path(reference)
    tol = Tolerance(nsigma, rtol)
    result = Comparison(product, reference)
    with _open(product) as ha, _open(reference) as hb:
        a, b = dict(_hdu_keys(ha)), dict(_hdu_keys(hb))
        result.differences += [Difference(k, "", (), "HDU only in the product")
                               for k in a if k not in b]
        result.differences += [Difference(k, "", (), "HDU only in the reference")
                               for k in b if k not in a]
        for label in (k for k in b if k in a):
            result.differences += _compare_header(label, a[label].header, b[label].header, tol)
            if isinstance(b[label], fits.BinTableHDU) and isinstance(a[label], fits.BinTableHDU):
                extname = str(b[label].header.get("EXTNAME", ""))
                result.differences += _compare_table(label, extname, a[label].data,
                                                     b[label].data, tol)
            elif isinstance(a[label], fits.BinTableHDU) != isinstance(b[label], fits.BinTableHDU):
                result.differences.append(Difference(label, "", (), "table vs image"))
            else:
                result.differences += _compare_image(label, a[label].data, b[label].data, tol)
    return result


def _products(folder: Path) -> dict[str, Path]:
    return {p.name: p for g in PRODUCT_GLOBS for p in sorted(folder.glob(g))
            if not p.name.startswith(".")}


def compare(product: str | Path, reference: str | Path, *, nsigma: float = 1.0,
            rtol: float = 1e-6) -> list[Comparison]:
    """Compare two files, or every product of a reference folder with its namesake."""
    product, reference = Path(product), Path(reference)
    for p in (product, reference):
        if not p.exists():
            raise InputDataError(f"{p}: no such file or folder")
    if product.is_dir() != reference.is_dir():
        raise InputDataError(f"{product} and {reference}: compare a file with a file or a "
                             "folder with a folder")
    if not reference.is_dir():
        return [compare_files(product, reference, nsigma=nsigma, rtol=rtol)]
    mine, refs = _products(product), _products(reference)
    if not refs:
        raise InputDataError(f"{reference}: no FITS products to compare with")
    out = []
    for name, ref in refs.items():
        if name in mine:
            out.append(compare_files(mine[name], ref, nsigma=nsigma, rtol=rtol))
        else:
            out.append(Comparison(product / name, ref,
                                  [Difference("FILE", "", (), "missing from the product folder")]))
    extra = sorted(set(mine) - set(refs))
    if extra:
        out[-1].notes.append(f"not in the reference (ignored): {', '.join(extra)}")
    return out


def format_report(comparisons: list[Comparison]) -> str:
    """The readable report ``ami3 compare`` prints."""
    bad = sum(not c.ok for c in comparisons)
    lines = [c.report() for c in comparisons]
    lines.append(f"{len(comparisons) - bad} of {len(comparisons)} product(s) match"
                 + ("" if not bad else f"; {bad} differ"))
    return "\n".join(lines)

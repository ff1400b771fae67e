"""The OIFITS writer gives the bytes astropy gives (BinTableHDU.from_columns + writeto).

The writer builds the binary tables itself (astropy's column objects made writing one
product take ~100 ms). The reference here is astropy's own table encoder fed the column
formats ami3 always used, so any difference in a card, a padding byte, a checksum or the
encoding of a logical, a string or a multi-dimensional column shows up as unequal bytes.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
from astropy.io import fits
from astropy.table import Column, Table
from test_oifits import _product

from ami3.datamodels import oifits as O
from ami3.datamodels.io import atomic_write_hdulist, atomic_write_tables, settled_card_config

CODES = {("b", 1): "L", ("u", 1): "B", ("i", 2): "I", ("i", 4): "J", ("i", 8): "K",
         ("f", 4): "E", ("f", 8): "D", ("c", 8): "C", ("c", 16): "M"}


def _astropy_column(name: str, col: Column) -> fits.Column:
    arr = np.asarray(col)
    kind, size = arr.dtype.kind, arr.dtype.itemsize
    if kind in "US":
        return fits.Column(name=name, format=f"{max(size // 4 if kind == 'U' else size, 1)}A",
                           array=arr)
    if (kind, size) not in CODES:
        arr = arr.astype(np.int64 if kind in "iu" else np.float64)
        kind, size = arr.dtype.kind, arr.dtype.itemsize
    repeat = int(np.prod(arr.shape[1:])) if arr.ndim > 1 else 1
    dim = "(" + ",".join(str(n) for n in reversed(arr.shape[1:])) + ")" if arr.ndim > 2 else None
    return fits.Column(name=name, format=f"{repeat}{CODES[(kind, size)]}",
                       unit=O._unit_string(col.unit), dim=dim, array=arr)


def _astropy_write(oi: O.OIFits, path) -> bytes:
    def hdu(tab, extname):
        out = fits.BinTableHDU.from_columns(
            [_astropy_column(n, tab[n]) for n in tab.colnames], name=extname)
        O._add_meta(out.header, tab)
        return out

    hdul = fits.HDUList([fits.PrimaryHDU(header=O._stamped_primary(oi)),
                         hdu(oi.target, "OI_TARGET")])
    if oi.array is not None:
        hdul.append(hdu(oi.array, "OI_ARRAY"))
    hdul.extend(hdu(t, "OI_WAVELENGTH") for t in oi.wavelength.values())
    for extname, group in (("OI_CORR", oi.corr), ("OI_VIS", oi.vis), ("OI_VIS2", oi.vis2),
                           ("OI_T3", oi.t3), ("OI_FLUX", oi.flux), ("OI_Q4", oi.q4)):
        hdul.extend(hdu(t, extname) for t in group)
    for key, tab in oi.extra.items():
        hdul.append(hdu(tab, tab.meta.get("EXTNAME", key.split("#")[0])))
    return atomic_write_hdulist(hdul, path).read_bytes()


def _zoo(nrows: int) -> Table:
    """Every column kind the writer handles, with units, TDIM and header keywords."""
    rng = np.random.default_rng(nrows)
    t = Table()
    t["FLAG"] = rng.random((nrows, 3)) > 0.5
    t["ONE"] = rng.random(nrows) > 0.5
    t["U8"] = rng.integers(0, 255, nrows).astype(np.uint8)
    t["I1"] = rng.integers(-100, 100, nrows).astype(np.int8)  # widened to K
    t["U2"] = rng.integers(0, 60000, nrows).astype(np.uint16)  # widened to K
    t["I2"] = rng.integers(-30000, 30000, nrows).astype(np.int16)
    t["I4"] = rng.integers(-2**31, 2**31 - 1, nrows).astype(np.int32)
    t["I8"] = rng.integers(-2**62, 2**62, nrows)
    t["F2"] = rng.normal(size=nrows).astype(np.float16)  # widened to D
    t["F4"] = Column(rng.normal(size=(nrows, 2)).astype(np.float32), unit="deg")
    t["F8"] = Column(rng.normal(size=nrows), unit="m/s")
    t["NAN"] = np.full(nrows, np.nan)
    t["C8"] = (rng.normal(size=nrows) + 1j * rng.normal(size=nrows)).astype(np.complex64)
    t["C16"] = rng.normal(size=nrows) + 1j * rng.normal(size=nrows)
    t["CUBE"] = Column(rng.normal(size=(nrows, 2, 3, 4)), unit="electron")
    t["TEXT"] = np.array([f"name {i}" * (i % 3) for i in range(nrows)], dtype="U16")
    t["BYTES"] = np.array([b"ab", b"", b"xyz"] * nrows, dtype="S3")[:nrows]
    t.meta.update({"EXTNAME": "ZOO", "INSNAME": "X" * 60, "COMMENT": ["one", "two"],
                   "HISTORY": "made by the test", "NREC": nrows, "GOOD": True,
                   "SCALE": 1.25e-7, "TTYPE1": "ignored", "NAXIS2": 99})
    return t


@pytest.mark.parametrize("nints", [1, 3])
def test_products_byte_identical_to_astropy(tmp_path, monkeypatch, nints):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    oi, _ = _product(nints=nints)
    for n, key in enumerate(["ZOO", "ZOO#2", "EMPTY"]):
        oi.extra[key] = _zoo([5, 1, 0][n])
        oi.extra[key].meta["EXTNAME"] = key.split("#")[0]
    ours = O.write_oifits(oi, tmp_path / "ours.fits").read_bytes()
    assert ours == _astropy_write(oi, tmp_path / "astropy.fits")
    with fits.open(tmp_path / "ours.fits", checksum=True) as hdul:  # sums verify (warnings
        assert [h.name for h in hdul][-3:] == ["ZOO", "ZOO", "EMPTY"]  # are errors here)
        assert np.array_equal(hdul["ZOO"].data["CUBE"], oi.extra["ZOO"]["CUBE"])


def test_tables_without_rows_or_tables(tmp_path, monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    primary = fits.Header([("OBJECT", "nothing")])
    only = atomic_write_tables(primary, [], tmp_path / "only.fits").read_bytes()
    hdul = fits.HDUList([fits.PrimaryHDU(header=primary.copy())])
    assert only == atomic_write_hdulist(hdul, tmp_path / "ref.fits").read_bytes()


def test_card_config_snapshot_is_restored_and_shared_by_threads():
    from astropy.io.fits import card

    own = card.conf
    seen = []

    def write():
        with settled_card_config():
            seen.append(card.conf.strip_header_whitespace)
            with settled_card_config():  # nests
                seen.append(card.conf.enable_record_valued_keyword_cards)

    threads = [threading.Thread(target=write) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert card.conf is own
    assert len(seen) == 8
    assert set(seen) <= {own.strip_header_whitespace, own.enable_record_valued_keyword_cards}

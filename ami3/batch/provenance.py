"""Batch provenance: what made a product (inputs' checksums, configuration hash, version).

Every product a batch run writes carries, in its primary header,

- ``AMI3VER``: the ami3 version,
- ``AMI3CFG``: the hash of the parameters of the steps that made it,
- ``AMI3INH``: a digest of all its raw inputs (file names and SHA-256 checksums),
- ``AMI3NIN`` and, per input ``n``, ``AMI3Innn`` (file name) and ``AMI3Cnnn`` (SHA-256).

A product whose cards match what the run would produce now is up to date and skipped.
Only file *names* are recorded (not folders), so products made from the same files in
different places, by different engines or job counts, have identical headers.
"""

from __future__ import annotations

import hashlib
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from astropy.io import fits

from ami3.stpipe.provenance import data_params, file_checksum, param_hash

VERSION_KEY = "AMI3VER"
CONFIG_KEY = "AMI3CFG"
DIGEST_KEY = "AMI3INH"
COUNT_KEY = "AMI3NIN"


def _name_key(i: int) -> str:
    return f"AMI3I{i:03d}"


def _sum_key(i: int) -> str:
    return f"AMI3C{i:03d}"


@dataclass(frozen=True)
class Provenance:
    """The provenance a product should have.

    inputs : ((file name, SHA-256 hex), ...) of the raw inputs, science first
    config_hash : 16 hex digits, :func:`config_hash` of the steps that made the product
    version : ami3 version
    """

    inputs: tuple[tuple[str, str], ...]
    config_hash: str
    version: str

    @property
    def digest(self) -> str:
        """SHA-256 (first 16 hex digits) over the inputs' names and checksums, in order."""
        text = "".join(f"{name}:{checksum}\n" for name, checksum in self.inputs)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def stamp(self, header: fits.Header) -> None:
        """Write the provenance cards, replacing any earlier ones (e.g. inherited)."""
        for key in [k for k in header if _is_batch_key(k)]:
            del header[key]
        header[VERSION_KEY] = (self.version, "ami3 version")
        header[CONFIG_KEY] = (self.config_hash, "ami3 batch: hash of the step parameters")
        header[DIGEST_KEY] = (self.digest, "ami3 batch: digest of input names+checksums")
        header[COUNT_KEY] = (len(self.inputs), "ami3 batch: number of raw inputs")
        for i, (name, checksum) in enumerate(self.inputs, start=1):
            header[_name_key(i)] = (name, f"input {i}")
            header[_sum_key(i)] = checksum  # 64 hex digits: no room for a comment

    def mismatch(self, header: fits.Header) -> str | None:
        """None when ``header`` records this provenance, else the reason it does not."""
        if CONFIG_KEY not in header or DIGEST_KEY not in header:
            return "product has no batch provenance"
        if str(header.get(VERSION_KEY, "")) != self.version:
            return f"ami3 version changed ({header.get(VERSION_KEY)} -> {self.version})"
        if header[CONFIG_KEY] != self.config_hash:
            return "configuration changed"
        if header[DIGEST_KEY] != self.digest:
            return "inputs changed: " + ", ".join(_changed_inputs(header, self.inputs))
        return None


def _is_batch_key(key: str) -> bool:
    return key in (CONFIG_KEY, DIGEST_KEY, COUNT_KEY) or (
        len(key) == 8 and key[:5] in ("AMI3I", "AMI3C") and key[5:].isdigit())


def _changed_inputs(header: fits.Header, inputs: tuple[tuple[str, str], ...]) -> list[str]:
    recorded = {}
    for i in range(1, int(header.get(COUNT_KEY, 0)) + 1):
        recorded[str(header.get(_name_key(i), ""))] = str(header.get(_sum_key(i), ""))
    changed = [name for name, checksum in inputs if recorded.get(name) != checksum]
    dropped = [name for name in recorded if name not in dict(inputs)]
    return changed + [f"{name} (no longer an input)" for name in dropped] or ["(order)"]


def config_hash(step_params: dict[str, dict[str, Any]], version: str) -> str:
    """Hash of the data-relevant parameters of some steps (output locations left out).

    step_params : {alias: {parameter: value}} of the steps that make the product
    """
    clean = {alias: data_params(params) for alias, params in step_params.items()}
    return param_hash({"steps": clean, "version": version})


def input_entry(path: str | Path) -> tuple[str, str]:
    """(file name, SHA-256) of one input file."""
    return Path(path).name, file_checksum(path)


def product_status(path: str | Path, wanted: Provenance) -> str | None:
    """None when ``path`` is a product with the wanted provenance, else why it is not.

    Only the primary header is read (fast, so an unchanged archive is checked quickly);
    products are written atomically, so a product that exists is complete. A file whose
    size is not a whole number of FITS blocks (damaged afterwards) is not taken.
    """
    path = Path(path)
    if not path.is_file():
        return "no product yet"
    if path.stat().st_size % 2880:
        return "product damaged (not a whole number of FITS blocks)"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            header = fits.getheader(path, 0)
    except (OSError, ValueError, TypeError, IndexError) as exc:
        return f"product unreadable ({exc})"
    return wanted.mismatch(header)

"""Provenance cards: ami3 version, step status, parameter hash, input checksums."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from astropy.io import fits


#: Parameters that say where (and whether) a product is written, not what it holds.
OUTPUT_PARAMS = frozenset({"save_results", "output_dir", "output_file"})


def data_params(params: dict[str, Any]) -> dict[str, Any]:
    """``params`` without the :data:`OUTPUT_PARAMS`: what a product's numbers depend on."""
    return {k: v for k, v in params.items() if k not in OUTPUT_PARAMS}


def param_hash(params: dict[str, Any]) -> str:
    """First 16 hex digits of the SHA-256 of the parameters as canonical JSON."""
    text = json.dumps(params, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def status_key(alias: str) -> str:
    """``S_<ALIAS>`` truncated to the 8-character FITS limit (``S_EXTRAC``)."""
    return ("S_" + alias.upper())[:8]


def hash_key(alias: str) -> str:
    """``P_<ALIAS>`` truncated to the 8-character FITS limit: the key of a step's parameter hash."""
    return ("P_" + alias.upper())[:8]


def stamp(header: fits.Header, alias: str, status: str, phash: str) -> None:
    """Record ami3's version, the step's status and its parameter hash in ``header``."""
    from ami3 import __version__

    header["AMI3VER"] = (__version__, "ami3 version")
    header[status_key(alias)] = (status, f"ami3 step {alias}")
    header[hash_key(alias)] = (phash, f"ami3 step {alias} parameter hash")


def inherit(source: fits.Header | None, target: fits.Header | None) -> None:
    """Copy earlier steps' provenance cards (S_*, P_*) that ``target`` lacks."""
    if source is None or target is None or source is target:
        return
    for card in source.cards:
        if card.keyword.startswith(("S_", "P_")) and card.keyword not in target:
            target[card.keyword] = (card.value, card.comment)


def file_checksum(path: str | Path, chunk: int = 1 << 20) -> str:
    """SHA-256 hex digest of a file."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            digest.update(block)
    return digest.hexdigest()

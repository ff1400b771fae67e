"""Which intermediates are saved changes nothing in the products.

The shipped configuration saves the final products (``_oi``, ``_caloi``); each step's
``save_results = true`` adds its own (``_badpix``, ``_crop``, ``_rawoi``). The products of
both runs are byte-identical (the step parameter hashes leave output choices out), and every
exposure step can still write its FITS/OIFITS intermediate from TOML.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from ami3.batch import BatchOptions, run_batch
from ami3.batch.make_reference import EPOCH, simulate_inputs
from ami3.runconfig import RunConfig

ALL_SAVED = {"badpix": {"save_results": True}, "crop": {"save_results": True},
             "extract": {"save_results": True}}


def _run(inputs: list[Path], out: Path, steps: dict) -> dict[str, bytes]:
    cfg = RunConfig(science=inputs, calibrators=[],
                    pipeline={"output_dir": str(out), "steps": steps})
    result = run_batch(cfg, BatchOptions(force=True))
    assert not result.failed, [i.line() for i in result.failed]
    return {p.name: p.read_bytes() for p in out.glob("*.fits")}


@pytest.mark.slow
def test_products_do_not_depend_on_the_intermediates_saved(tmp_path, monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", EPOCH)
    inputs = simulate_inputs(tmp_path / "inputs")
    default = _run(inputs, tmp_path / "default", {})
    everything = _run(inputs, tmp_path / "all", ALL_SAVED)
    assert sorted(n for n in default if "badpix" in n or "crop" in n or "rawoi" in n) == []
    for stem in (p.name.replace("_calints.fits", "") for p in inputs):
        for suffix in ("badpix", "crop", "rawoi"):
            assert f"{stem}_{suffix}.fits" in everything, (stem, suffix)
    assert sorted(n for n in default if n.endswith(("_oi.fits", "_caloi.fits"))) == sorted(default)
    for name, data in default.items():
        assert everything[name] == data, f"{name} differs when the intermediates are saved"


@pytest.mark.parametrize(("steps", "kept"), [({}, False), ({"crop": {"save_results": True}}, True),
                                             ({"badpix": {"save_results": True}}, True)])
def test_corrected_err_kept_only_for_a_saved_image_product(tmp_path, monkeypatch, steps, kept):
    """ERR after badpix is read by no later step: kept only where a saved product holds it."""
    from ami3.pipeline import build_pipeline
    from ami3.steps.crop import CropStep

    seen = []
    process = CropStep.process

    def spy(self, exposure):
        seen.append(exposure.err is not None)
        return process(self, exposure)

    monkeypatch.setattr(CropStep, "process", spy)
    inputs = simulate_inputs(tmp_path / "inputs")
    pipe = build_pipeline({"output_dir": str(tmp_path / "out"), "steps": steps})
    pipe.process_exposure(inputs[1])
    assert seen == [kept]

"""How well the centre channel's response maps model the splodge-scale channels.

Usage: ``PYTHONPATH=. .venv/bin/python benchmarks/scales_response.py``. Noiseless F480M
dmag-4 binaries at 150-1000 mas and a point source (2 integrations, offset (0.2, 0.1)
px) are extracted with ``splodge_scales = [0.95, 1.0, 1.05]``; per channel the target CP
minus the point source's is compared with ``SceneModel.binary`` of the product (the fit's
model: every channel through the centre channel's AMI3_RESPONSE maps). Printed: the
largest miss per channel, in deg and in % of the largest |CP|. The centre channel is the
exact-response reference (the single-channel check of ``tests/test_response.py``).
"""

from __future__ import annotations

import logging
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from ami3.datamodels.calints import read_calints
from ami3.datamodels.observables import channel_list
from ami3.instrument.orientation import sep_pa_to_radec
from ami3.modelling.data import fitdata_from_oifits
from ami3.modelling.models import SceneModel
from ami3.simulate import SimParams, simulate_exposure
from ami3.steps.extract import ExtractStep

SCALES = [0.95, 1.0, 1.05]
CASES = ((150.0, 60.0, 40.0), (330.0, 60.0, 40.0), (500.0, 60.0, 40.0), (1000.0, 200.0, 15.0))
CUT = (slice(None), slice(6, 75), slice(6, 75))
ERRS = ("vis_amp_err", "vis_phi_err", "v2_err", "t3amp_err", "cp_err", "ca_err")


def _extract(folder: Path, name: str, **kw):
    exp = read_calints(simulate_exposure(SimParams(**kw)).write(folder / f"{name}_calints.fits"))
    cut = exp.replace(sci=exp.sci[CUT], dq=exp.dq[CUT], err=None, origin=(6, 6))
    step = ExtractStep(save_results=False, save_oi=False, splodge_scales=SCALES)
    step.run(cut)
    return step.mean


def _unit_errors(c):
    """Noiseless products: unit errors (zeros are unusable)."""
    return replace(c, cp_cov=np.eye(35), **{k: np.ones_like(getattr(c, k)) for k in ERRS})


def main() -> None:
    logging.disable(logging.WARNING)
    for sep, pa, roll in CASES:
        with tempfile.TemporaryDirectory(prefix="ami3_scales_") as tmp:
            common = dict(nints=2, noiseless=True, photons=1e7, roll_deg=roll,
                          offset_px=(0.2, 0.1))
            point = _extract(Path(tmp), "p", **common)
            target = _extract(Path(tmp), "b", scene="binary", sep_mas=sep, pa_deg=pa,
                              dmag=4.0, **common)
        m = _unit_errors(target)
        m.side_channels = [_unit_errors(c) for c in target.side_channels]
        m.channel_cp_cov = np.eye(35 * len(SCALES))
        data = fitdata_from_oifits(m.to_oifits())
        model = np.rad2deg(SceneModel(data).binary(*sep_pa_to_radec(sep, pa), 10 ** -1.6)[1])
        out = []
        for s, c, p in zip(SCALES, channel_list(target), channel_list(point), strict=True):
            e = model[np.isclose(data.cp_wave, c.wavelength, rtol=1e-6)]
            miss = np.abs(c.cp - p.cp - e).max()
            out.append(f"s={s}: {miss:.3f} deg = {100 * miss / np.abs(e).max():5.2f} %")
        print(f"sep {sep:6.0f} mas: " + "; ".join(out), flush=True)


if __name__ == "__main__":
    main()

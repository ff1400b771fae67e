"""One validation: ``ami3 config validate`` and ``ami3 run`` refuse the same bad values,
every problem at once, before anything is written; ``config show`` prints every section;
the TOML parser falls back to tomli on Python 3.10."""

from __future__ import annotations

import importlib
import sys
import types
from pathlib import Path

import pytest

from ami3._toml import tomllib
from ami3.cli import main

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> tuple[Path, Path]:
    """One small simulated science exposure and one calibrator (real calints files)."""
    from ami3.simulate import SimParams, simulate_exposure

    folder = tmp_path_factory.mktemp("inputs")
    common = dict(nints=2, photons=1e5, n_wavelengths=3, visit_seed=3)
    sci, cal = folder / "jw1_nis_calints.fits", folder / "jw2_nis_calints.fits"
    simulate_exposure(SimParams(scene="binary", sep_mas=200.0, dmag=2.0, seed=1,
                                **common)).write(sci)
    simulate_exposure(SimParams(seed=2, is_psf=True, **common)).write(cal)
    return sci, cal


def _config(tmp_path: Path, inputs: tuple[Path, Path], body: str, more_inputs: str = "") -> Path:
    sci, cal = inputs
    cfg = tmp_path / "run.toml"
    cfg.write_text(f'[inputs]\nscience = ["{sci}"]\ncalibrators = ["{cal}"]\n{more_inputs}\n'
                   f'{body}\n')
    return cfg


def _no_gpu() -> bool:
    import torch

    return not torch.cuda.is_available()


#: case: (more [inputs] lines, TOML after [inputs], the key the message names, its words)
BAD_VALUES = {
    "device-not-a-device": ("", '[steps.badpix]\ndevice = "cuda:banana"',
                            "steps.badpix.device", "not a torch device"),
    "dq-flag-misspelt": ("", '[steps.badpix]\ndq_bits = ["DO_NOT_USE", "JUMP_DETT"]',
                         "steps.badpix.dq_bits", "did you mean 'JUMP_DET'"),
    "clip-observable": ("", '[steps.clip]\nobservables = ["cp", "v3"]',
                        "steps.clip.observables", "'v3'"),
    "fit-observable": ("", '[steps.fit]\nskip = false\nobservables = "cp,v3"',
                       "steps.fit.observables", "'v3'"),
    "jobs-not-integer": ("", '[execution]\njobs = "two"', "execution.jobs", "'two'"),
    "execution-unknown-key": ("", "[execution]\njob = 2", "execution",
                              "did you mean 'jobs'"),
    "inputs-unknown-key": ('calibrator_target = ["HD 1"]', "", "inputs",
                           "did you mean 'calibrator_targets'"),
    "group-not-an-array": ("", '[inputs.groups]\nscience = "jw1*"', "inputs.groups",
                           "not a valid list"),
    "group-unknown-key": ("", '[[inputs.groups]]\nscience = "jw1*"\ncalibrator = "jw2*"',
                          "inputs.groups[0]", "did you mean 'calibrators'"),
    "group-without-calibrators": ("", '[[inputs.groups]]\nscience = "jw1*"',
                                  "inputs.groups[0].calibrators", "missing"),
    "section-misspelt": ("", "[exectuion]\njobs = 2", "exectuion", "did you mean 'execution'"),
    "step-misspelt": ("", "[steps.extarct]\nmethod = 'fft'", "extarct",
                      "did you mean 'extract'"),
    "parameter-misspelt": ("", "[steps.crop]\nsizee = 40", "sizee", "did you mean 'size'"),
    "pipeline-skip": ("", "[pipeline]\nskip = true", "pipeline.skip", "per step"),
    "pipeline-suffix": ("", '[pipeline]\nsuffix = "x"', "pipeline.suffix", "per step"),
    "pipeline-output-file": ("", '[pipeline]\noutput_file = "a.fits"', "pipeline.output_file",
                             "per step"),
    "pipeline-save-results": ("", "[pipeline]\nsave_results = false", "pipeline.save_results",
                              "per step"),
}


@pytest.mark.parametrize("case", sorted(BAD_VALUES))
def test_validate_and_run_refuse_bad_value_before_writing(case, tmp_path, inputs, capsys):
    more_inputs, body, key, words = BAD_VALUES[case]
    cfg = _config(tmp_path, inputs, body, more_inputs)
    assert main(["config", "validate", str(cfg)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and key in err and words in err, err
    out = tmp_path / "out"
    out.mkdir()
    assert main(["run", str(cfg), "--output-dir", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert key in err and words in err, err
    assert sorted(out.iterdir()) == [], "the refused run wrote into its output folder"


@pytest.mark.skipif(not _no_gpu(), reason="this machine has CUDA")
def test_cuda_without_a_gpu_is_refused_before_writing(tmp_path, inputs, capsys):
    cfg = _config(tmp_path, inputs, '[steps.badpix]\ndevice = "cuda"\n'
                  '[steps.extract]\ndevice = "cuda:0"')
    assert main(["config", "validate", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "steps.badpix.device" in err and "steps.extract.device" in err
    assert "CUDA is not available" in err
    out = tmp_path / "out"
    out.mkdir()
    assert main(["run", str(cfg), "--output-dir", str(out)]) == 2
    assert sorted(out.iterdir()) == []


def test_every_problem_is_listed_at_once(tmp_path, inputs, capsys):
    body = "\n".join(BAD_VALUES[c][1] for c in ("device-not-a-device", "jobs-not-integer",
                                                 "pipeline-skip", "clip-observable"))
    body = body.replace("[steps.badpix]", "[steps.badpix]\nwindow = 9")
    cfg = _config(tmp_path, inputs, body)
    assert main(["config", "validate", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "5 problems" in err
    for key in ("steps.badpix.device", "steps.badpix.window", "execution.jobs",
                "pipeline.skip", "steps.clip.observables"):
        assert key in err


def test_device_check_imports_torch_only_for_a_device_other_than_cpu():
    from ami3.stpipe.params import torch_device

    check = torch_device("cpu", "cuda")
    with pytest.MonkeyPatch.context() as m:
        m.setitem(sys.modules, "torch", None)  # an import of torch now fails
        assert check("cpu") is None
        with pytest.raises(ImportError):
            check("cuda")
    assert "not a torch device" in check("cuda:banana")
    assert "ami3 runs on cpu or cuda" in check("meta")
    import torch

    if torch.cuda.is_available():
        assert check("cuda") is None
        assert "CUDA device(s)" in check(f"cuda:{torch.cuda.device_count()}")
    else:
        assert "CUDA is not available" in check("cuda:0")


def test_dq_flags_are_the_jwst_pixel_flags():
    from ami3.instrument import DQ

    # jwst / stdatamodels dqflags.pixel: one flag per bit, 0 to 31
    assert sorted(int(m).bit_length() - 1 for m in DQ) == list(range(32))
    assert (DQ.DO_NOT_USE, DQ.JUMP_DET, DQ.OUTLIER, DQ.HOT, DQ.REFERENCE_PIXEL) == (
        1, 4, 16, 2048, 2**31)
    from ami3.steps.badpix import BadPixStep

    BadPixStep(dq_bits=["do_not_use", "HOT", "NO_GAIN_VALUE"])  # any case, any jwst flag


def test_config_show_prints_every_section_with_help(capsys):
    assert main(["config", "show"]) == 0
    text = capsys.readouterr().out
    data = tomllib.loads(text)
    assert set(data) == {"inputs", "execution", "pipeline", "steps"}
    assert set(data["inputs"]) == {"science", "calibrators", "association",
                                   "calibrator_targets", "roles"}
    assert data["execution"] == {"backend": "local", "jobs": 1, "scheduler": "",
                                 "threads_per_worker": 1, "allow_uncalibrated": False}
    assert "# [[inputs.groups]]" in text  # a commented example of the override tables
    lines = text.splitlines()
    for i, line in enumerate(lines):  # every key has its help comment just above
        if line and not line.startswith(("#", "[")):
            assert lines[i - 1].startswith("# "), line


def test_config_show_of_a_file_prints_the_effective_config(tmp_path, capsys):
    cfg = tmp_path / "mine.toml"
    cfg.write_text('[inputs]\nscience = "sci/*.fits"\ncalibrator_targets = ["HD 1"]\n'
                   '[[inputs.groups]]\nscience = "jw1*"\ncalibrators = ["jw2*"]\n'
                   '[execution]\njobs = 2\n[pipeline]\noutput_dir = "out"\n'
                   '[steps.extract]\nmethod = "fft"\n')
    assert main(["config", "show", str(cfg), "--set", "steps.crop.size=40"]) == 0
    text = capsys.readouterr().out
    data = tomllib.loads(text)
    assert data["inputs"]["science"] == ["sci/*.fits"]
    assert data["inputs"]["calibrator_targets"] == ["HD 1"]
    assert data["inputs"]["groups"] == [{"science": ["jw1*"], "calibrators": ["jw2*"]}]
    assert data["execution"]["jobs"] == 2 and data["execution"]["backend"] == "local"
    assert data["pipeline"] == {"output_dir": "out"}
    assert data["steps"]["crop"]["size"] == 40 and data["steps"]["extract"]["method"] == "fft"
    assert data["steps"]["crop"]["method"] == "fourier"  # a default, shown
    assert data["steps"]["badpix"]["save_results"] is False  # the shipped default
    assert data["steps"]["clip"]["save_results"] is True
    default = tomllib.loads((REPO / "ami3" / "configs" / "ami3.toml").read_text())
    for alias, values in default["steps"].items():
        assert set(data["steps"][alias]) == set(values), alias
    bad = tmp_path / "bad.toml"
    bad.write_text("[execution]\njobs = 'two'\n")
    assert main(["config", "show", str(bad)]) == 2
    assert "execution.jobs" in capsys.readouterr().err


def test_toml_falls_back_to_tomli_without_tomllib(monkeypatch):
    """Python 3.10 has no tomllib: ami3 then parses with tomli (same API)."""
    import ami3._toml as toml_module

    calls = []
    fake = types.ModuleType("tomli")
    fake.TOMLDecodeError = tomllib.TOMLDecodeError
    fake.load = tomllib.load

    def loads(text, **kw):
        calls.append(text)
        return tomllib.loads(text, **kw)

    fake.loads = loads
    real = tomllib
    with monkeypatch.context() as m:
        m.setitem(sys.modules, "tomllib", None)  # `import tomllib` now fails
        m.setitem(sys.modules, "tomli", fake)
        importlib.reload(toml_module)
        try:
            assert toml_module.tomllib is fake
            from ami3.stpipe.config import parse_assignment

            assert parse_assignment("steps.crop.size=40") == {"steps": {"crop": {"size": 40}}}
            assert calls == ["v = 40"]
        finally:
            m.undo()
            importlib.reload(toml_module)
    assert toml_module.tomllib is real


def test_only_the_compat_module_imports_tomllib():
    offenders = [str(p.relative_to(REPO)) for p in (REPO / "ami3").rglob("*.py")
                 if p.name != "_toml.py" and any(
                     line.strip() in ("import tomllib", "import tomli")
                     or line.strip().startswith(("import tomllib ", "from tomllib"))
                     for line in p.read_text().splitlines())]
    assert offenders == []

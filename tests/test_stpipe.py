"""The Step/Pipeline framework, exercised with test-only steps."""

import numpy as np
import pytest
from astropy.io import fits

from ami3.errors import ConfigError
from ami3.stpipe import Param, Pipeline, Step, parse_assignment, product_stem


class Product:
    """A minimal product: a header, a name and a write method."""

    def __init__(self, value, filename="jw0001_nis_calints.fits"):
        self.value = value
        self.filename = filename
        self.header = fits.Header()

    def write(self, path, overwrite=False):
        fits.HDUList([fits.PrimaryHDU(np.array([self.value]), header=self.header)]).writeto(
            path, overwrite=overwrite)


class AddStep(Step):
    """Add a number."""

    class_alias = "add"
    default_suffix = "added"
    spec = (Param("amount", float, 1.0, "what to add", bounds=(-10, 10)),
            Param("mode", str, "plain", "how", choices=("plain", "twice")))

    def process(self, p):
        k = 2 if self.mode == "twice" else 1
        return Product(p.value + k * self.amount, p.filename)


class ScaleStep(Step):
    """Multiply by a number."""

    class_alias = "scale"
    default_suffix = "scaled"
    spec = (Param("factor", int, 2, "multiplier"),)

    def process(self, p):
        return Product(p.value * self.factor, p.filename)


class Chain(Pipeline):
    class_alias = "chain"
    step_defs = {"add": AddStep, "scale": ScaleStep}


def test_defaults_config_overrides_order():
    assert AddStep.call(Product(1.0)).value == 2.0
    assert AddStep.call(Product(1.0), config={"amount": 3.0}).value == 4.0
    assert AddStep.call(Product(1.0), config={"amount": 3.0}, amount=5.0).value == 6.0


def test_config_file(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[steps.add]\namount = 2.5\nmode = 'twice'\n")
    assert AddStep.call(Product(0.0), config=cfg).value == 5.0


def test_unknown_key_names_it_and_lists_valid():
    with pytest.raises(ConfigError, match="unknown parameter 'amout'.*amount"):
        AddStep({"amout": 1.0})


@pytest.mark.parametrize("bad,msg", [({"amount": 20.0}, r"steps.add.amount: 20.0 is outside"),
                                     ({"amount": "x"}, r"'x' is not a valid number"),
                                     ({"mode": "thrice"}, r"'thrice' is not one of"),
                                     ({"skip": 1}, r"skip: 1 is not a valid boolean")])
def test_bad_values_name_parameter_value_rule(bad, msg):
    with pytest.raises(ConfigError, match=msg):
        AddStep(bad)


def test_all_problems_reported_at_once():
    with pytest.raises(ConfigError) as info:
        Chain({"steps": {"add": {"amount": 99.0, "mode": "no"}, "scael": {}}})
    text = str(info.value)
    assert "3 problems" in text and "scael" in text and "amount" in text and "mode" in text


def test_int_param_rejects_float_and_bool():
    with pytest.raises(ConfigError):
        ScaleStep({"factor": 2.5})
    with pytest.raises(ConfigError):
        ScaleStep({"factor": True})


def test_skip_passes_input_through_and_stamps():
    p = Product(3.0)
    out = AddStep.call(p, skip=True)
    assert out is p and p.header["S_ADD"] == "SKIPPED"


def test_provenance_and_saving(tmp_path):
    out = AddStep.call(Product(1.0), save_results=True, output_dir=str(tmp_path))
    path = tmp_path / "jw0001_nis_added.fits"
    h = fits.getheader(path)
    assert h["S_ADD"] == "COMPLETE" and "AMI3VER" in h and len(h["P_ADD"]) == 16
    assert out.header["P_ADD"] != AddStep.call(Product(1.0), amount=2.0).header["P_ADD"]
    AddStep.call(Product(1.0), save_results=True, output_dir=str(tmp_path), suffix="mine")
    assert (tmp_path / "jw0001_nis_mine.fits").exists()


def test_no_save_by_default(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    AddStep.call(Product(1.0))
    assert list(tmp_path.iterdir()) == []


def test_pipeline_chains_saves_intermediates_and_skips(tmp_path):
    cfg = {"output_dir": str(tmp_path),
           "steps": {"add": {"save_results": True, "amount": 1.0},
                     "scale": {"save_results": True, "factor": 3}}}
    assert Chain(cfg).run(Product(1.0)).value == 6.0
    assert fits.getdata(tmp_path / "jw0001_nis_added.fits")[0] == 2.0
    assert fits.getdata(tmp_path / "jw0001_nis_scaled.fits")[0] == 6.0
    cfg["steps"]["add"]["skip"] = True
    out = Chain(cfg).run(Product(1.0))
    assert out.value == 3.0 and out.header["S_ADD"] == "SKIPPED"


def test_render_defaults_parses_and_validates():
    from ami3._toml import tomllib

    data = tomllib.loads(Chain.render_defaults())
    assert data["steps"]["add"]["amount"] == 1.0
    Chain({**data["chain"], "steps": data["steps"]})


def test_parse_assignment_and_stem():
    assert parse_assignment("steps.extract.window_radius=30") == {
        "steps": {"extract": {"window_radius": 30}}}
    assert parse_assignment("a.b=fft") == {"a": {"b": "fft"}}
    with pytest.raises(ConfigError):
        parse_assignment("nothing")
    assert product_stem("dir/jw01093012001_03102_00001_nis_calints.fits") == \
        "jw01093012001_03102_00001_nis"
    assert product_stem("x_nis_rawoi.fits") == "x_nis"

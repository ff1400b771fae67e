"""Start-up stays light: the command line and the pipeline's parameters need no science.

torch, matplotlib, dask, scipy, skimage and astropy are imported by the functions that use them,
so ``ami3 --help``, ``ami3 config show`` and ``config validate`` start in a fraction of a
second. Each check runs in a fresh interpreter (this one has imported everything).
"""

import importlib
import json
import subprocess
import sys

import pytest

HEAVY = ("torch", "matplotlib", "dask", "distributed", "emcee", "scipy", "skimage", "astropy")

BUILD = """
import ami3.cli, ami3.pipeline
ami3.cli.build_parser()
pipe = ami3.pipeline.build_pipeline({})
text = ami3.pipeline.render_default_config()
"""


def _imported_after(code: str) -> list[str]:
    probe = (code + "\nimport json, sys\n"
             f"print(json.dumps(sorted(m for m in {HEAVY!r} if m in sys.modules)))\n")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("code", ["import ami3.cli", "import ami3.pipeline", BUILD],
                         ids=["cli", "pipeline", "build-default-pipeline"])
def test_no_heavy_module_at_start_up(code):
    assert _imported_after(code) == []


def test_step_specs_without_science():
    code = "from ami3.steps.badpix import BadPixStep\nfrom ami3.steps.crop import CropStep\n" \
           "from ami3.steps.extract import ExtractStep\n" \
           "for s in (BadPixStep, CropStep, ExtractStep): s()\n"
    assert _imported_after(code) == []


def test_choice_names_match_the_science():
    from ami3.core import centring, names, observables, splodges, windows

    assert centring.METHODS is names.CENTRING_METHODS
    assert splodges.METHODS is names.SPLODGE_METHODS
    assert windows.WINDOW_KINDS is names.WINDOW_KINDS
    assert observables.FRINGE_WEIGHTS is names.FRINGE_WEIGHTS


@pytest.mark.parametrize("package", ["ami3.simulate", "ami3.instrument"])
def test_package_names_resolve_on_use(package):
    """The packages load their modules on first use and still offer every public name."""
    pkg = importlib.import_module(package)
    assert sorted(pkg._HOMES) == sorted(pkg.__all__)
    for name in pkg.__all__:
        assert getattr(pkg, name) is getattr(
            importlib.import_module(f"{package}.{pkg._HOMES[name]}"), name)
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        pkg.nothing  # noqa: B018


def test_help_without_numpy():
    """``ami3 --help`` builds every sub-command's parser from plain constants."""
    code = "import ami3.cli, sys\nami3.cli.build_parser()\n" \
           "print(sorted(m for m in ('numpy', 'astropy') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]"
    assert _imported_after("import ami3.simulate.params") == []

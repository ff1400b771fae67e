"""The ``fit`` step: companion fit of a calibrated product (skipped by default).

Runs after ``calibrate`` on its product (``MeanObservables``, an ``OIFits`` or a
``*_caloi.fits`` path) and writes ``<stem>_fit.json``, ``<stem>_chi2map.png`` and, when
asked, the corner plot and detection limits (see ``ami3 fit``). The science is in
:mod:`ami3.modelling`; the product is a :class:`ami3.modelling.FitResult`.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from ami3.stpipe import Param, Step, product_stem, unknown_value

if TYPE_CHECKING:  # the modelling stack (emcee, matplotlib) loads only when a fit runs
    from ami3.modelling import FitOptions, FitResult


#: Observables the fit can use.
FIT_OBSERVABLES = ("cp", "v2", "ca")


def parse_observables(text: str) -> frozenset[str]:
    """``"cp, V2"`` -> {"cp", "v2"}."""
    return frozenset(o.strip().lower() for o in text.split(",") if o.strip())


def observables_problem(text: str) -> str | None:
    """The parameter check of ``observables``: a non-empty subset of FIT_OBSERVABLES."""
    obs = parse_observables(text)
    if not obs:
        return f"{text!r} names no observable; use a subset of {', '.join(FIT_OBSERVABLES)}"
    unknown = sorted(obs - set(FIT_OBSERVABLES))
    return unknown_value(unknown[0], FIT_OBSERVABLES, "observable") if unknown else None


def read_calibrated(path) -> Any:
    """A calibrated product from disk: KPFITS (kernel phases) or OIFITS."""
    from ami3.datamodels.kpfits import is_kpfits, read_kpfits
    from ami3.datamodels.oifits import read_oifits

    return read_kpfits(path) if is_kpfits(path) else read_oifits(path)


class FitStep(Step):
    """Binary (companion) fit of the calibrated observables."""

    class_alias = "fit"
    default_suffix = "fit"
    common_defaults = {"skip": True, "save_results": True}
    input_loader = staticmethod(read_calibrated)
    spec = (
        Param("observables", str, "cp,v2", "comma-separated subset of cp,v2,ca",
              validator=observables_problem),
        Param("sep_range", list, [], "search annulus [min, max] in mas; [] = automatic",
              item=float, sizes=(0, 2)),
        Param("step", float, 0.0, "grid step in mas; 0 = lambda_min / (4 B_max)",
              bounds=(0.0, None)),
        Param("search_box", list, [], "search box [dra1, dra2, ddec1, ddec2] mas; [] = none",
              item=float, sizes=(0, 4)),
        Param("mcmc", bool, False, "emcee posteriors and a corner plot"),
        Param("limits", bool, False, "3-sigma detection limits (Absil, injection-recovery)"),
        Param("v2_scale", str, "auto", "free V2 calibration factor per file: auto (on where "
              "the primary is unresolved), on, off", choices=("auto", "on", "off")),
    )

    def options(self) -> FitOptions:
        """The FitOptions these parameters ask for."""
        from ami3.modelling import FitOptions
        from ami3.modelling.fit import V2_SCALE_CHOICES

        return FitOptions(observables=parse_observables(self.observables),
                          v2_scale=V2_SCALE_CHOICES[self.v2_scale],
                          sep_range=tuple(self.sep_range) if self.sep_range else None,
                          step=self.step or None,
                          box=tuple(self.search_box) if self.search_box else None,
                          mcmc=self.mcmc, limits=self.limits)

    def process(self, product: Any) -> FitResult:
        """Fit a companion to the calibrated observables ``product`` (an OIFITS product or
        object); returns the FitResult."""
        from ami3.datamodels.kpfits import KernelPhaseProduct
        from ami3.modelling import fit_companion, fitdata_from_oifits
        from ami3.modelling.data import fitdata_from_kpfits

        name = getattr(product, "filename", None) or self.input_name or "caloi"
        if isinstance(product, KernelPhaseProduct):  # kernel phases: always all of them
            data = fitdata_from_kpfits(product, name=Path(str(name)).name)
            return fit_companion([data], self.options())
        oif = product.to_oifits() if hasattr(product, "to_oifits") else product
        data = fitdata_from_oifits(oif, name=Path(str(name)).name)
        return fit_companion([data], self.options())

    def planned_outputs(self, input_name: str) -> list[tuple[Path, str]]:
        """(path, "steps.fit") of every product the fit would write for ``input_name`` (none when
        skipped or not saving)."""
        if self.skip or not self.save_results:
            return []
        from ami3.modelling.products import product_names

        names = product_names(product_stem(input_name), mcmc=self.mcmc, limits=self.limits)
        return [(self.resolved_output_dir / n, "steps.fit") for n in names]

    def save_product(self, product: FitResult, suffix: str | None = None) -> Path:
        """Write the fit's products (``_fit.json``, plots, limits) under the input's stem; returns
        the first path."""
        from ami3.modelling.products import write_products

        stem = product_stem(self.input_name or product.names[0])
        paths = write_products(product, self.resolved_output_dir, stem)
        for p in paths:
            self.log.info("saved %s", p)
        return paths[0]

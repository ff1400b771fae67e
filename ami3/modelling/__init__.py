"""Scene modelling of interferometric observables (any OIFITS, v1 or v2).

Binary (point companions around a point or uniform-disk primary) models with bandwidth
smearing and optional field-of-view attenuation (for ami3 products: the extraction's own
per-baseline response maps, AMI3_RESPONSE, and photocentre centring); correlated-
closure-phase statistics; vectorised grid search with joint multi-file fits and alias
listing; emcee posteriors; 3-sigma detection limits (Absil et al. 2011 and
injection-recovery) and their photon-noise floor from the facts-page formula.
"""

from ami3.modelling.data import FitData, FovWindow, fitdata_from_oifits, load_fitdata
from ami3.modelling.fit import Companion, FitOptions, FitResult, fit_companion
from ami3.modelling.floor import PhotonLimit, photon_noise_limit, sigma_cp_photon
from ami3.modelling.limits import LimitsResult, detection_limits
from ami3.modelling.mcmc import McmcResult, run_mcmc
from ami3.modelling.models import SceneModel, companion_phasor, fov_attenuation, ud_visibility
from ami3.modelling.response import WindowResponse, window_response
from ami3.modelling.search import (
    Grid,
    Minimum,
    SearchResult,
    Term,
    grid_chi2,
    make_grid,
    make_terms,
    search,
)
from ami3.modelling.stats import (
    Whitener,
    build_whitener,
    chi2_logsf,
    closure_basis,
    closure_operator,
    nsigma,
    sigma_from_logp,
)

__all__ = [
    "FitData", "FovWindow", "fitdata_from_oifits", "load_fitdata", "Companion", "FitOptions",
    "FitResult", "fit_companion", "LimitsResult", "detection_limits", "McmcResult",
    "run_mcmc", "SceneModel", "companion_phasor", "fov_attenuation", "ud_visibility", "Grid",
    "Minimum", "SearchResult", "Term", "grid_chi2", "make_grid", "make_terms", "search",
    "Whitener", "build_whitener", "chi2_logsf", "closure_basis", "closure_operator",
    "nsigma", "sigma_from_logp", "PhotonLimit", "photon_noise_limit", "sigma_cp_photon",
    "WindowResponse", "window_response",
]

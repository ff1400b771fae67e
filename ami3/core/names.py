"""The names the step parameters choose from, importable without numpy, torch or scipy.

The science modules re-export them (``ami3.core.centring.METHODS`` and so on); the step
modules take them from here so that building a pipeline (``ami3 config show``) does not
import the science.
"""

#: PSF-centre estimators of ``ami3.core.centring``.
CENTRING_METHODS = ("fourier", "centroid")
#: Splodge sampling methods of ``ami3.core.splodges``.
SPLODGE_METHODS = ("dft", "fft", "gauss", "square", "fringe")
#: Image-plane windows of ``ami3.core.windows``.
WINDOW_KINDS = ("supergauss", "hanning", "none")
#: Pixel weights of the fringe fit (``ami3.core.observables.ExtractOptions``).
FRINGE_WEIGHTS = ("noise", "uniform")
#: Largest ``fringe_reach``, pixels (the moved point sources stay well inside the padding).
FRINGE_MAX_REACH = 12.0

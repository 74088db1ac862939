"""Pictures of ``tibin eval --out results.json`` files.

* :func:`load_results` reads and validates a results file (:mod:`tibin.results`; re-exported
  here),
* :func:`plot_results` writes static PNGs (utilization / items per episode, histograms, the best
  and worst bins in 3D),
* :func:`write_viewer` writes one self-contained interactive HTML page for one episode.

Importing this package is cheap: matplotlib is imported only when a plot is drawn.
"""

from ..results import load_results, validate_results
from .html import write_viewer
from .plots import PLOT_NAMES, plot_results

__all__ = ["PLOT_NAMES", "load_results", "plot_results", "validate_results", "write_viewer"]

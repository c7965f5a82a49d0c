"""Map building over a dataset: one pass over the scans feeds every requested method.

Behind ``dynmap map``, ``dynmap compare``, ``dynmap run`` and ``dynmap demo``. Per scan:
read → projection → network → back-projection → insertion into each method's map, with the
ground truth and the network's IoU accumulated on the way where the data has labels.

* :mod:`~dynmap.pipeline.mapping.config`: :class:`MapRunConfig`, what a run needs;
* :mod:`~dynmap.pipeline.mapping.methods`: the :class:`MapMethod` registry;
* :mod:`~dynmap.pipeline.mapping.inputs`: reader, predictor, sensor, poses, labels;
* :mod:`~dynmap.pipeline.mapping.state`: :class:`RunState`, what a checkpoint holds and
  chunks sum to;
* :mod:`~dynmap.pipeline.mapping.results`: :class:`RunResults` (``metrics.json``), scoring
  and every file of a finished run;
* :mod:`~dynmap.pipeline.mapping.run`: the per-scan steps and the single-process engine
  :func:`run_maps` (the Ray engine: :mod:`dynmap.pipeline.distributed`).
"""

from dynmap.pipeline.mapping.config import MapRunConfig, load_run_config, make_run_config
from dynmap.pipeline.mapping.methods import METHODS, REGISTRY, MapMethod, method_label
from dynmap.pipeline.mapping.results import RunResults
from dynmap.pipeline.mapping.run import run_maps
from dynmap.pipeline.mapping.state import RunState

__all__ = ["METHODS", "REGISTRY", "MapMethod", "MapRunConfig", "RunResults", "RunState",
           "load_run_config", "make_run_config", "method_label", "run_maps"]

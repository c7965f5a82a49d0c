"""Map building and batch inference on Ray (``dynmap map/compare/run/predict --ray``).

Modules: :mod:`~dynmap.pipeline.distributed.session` (:class:`RayOptions`, the Ray session),
:mod:`~dynmap.pipeline.distributed.engine` (the mapping engine),
:mod:`~dynmap.pipeline.distributed.shards` (sharded maps and EM on shards),
:mod:`~dynmap.pipeline.distributed.predict` (batch inference).

The counting map is additive: α and β are sums over beams, so the map of many scans is the
sum of the maps of its parts, and so are the ground-truth counts
(:class:`~dynmap.evaluation.map_metrics.CellLabelCounts`: labelled points per cell) and the
network's IoU confusion matrix. This module uses that on `Ray <https://www.ray.io>`_:

1. the selected scans of a sequence (or of many sequences, :func:`run_sequences_ray`) are cut
   into chunks of consecutive scans; a Ray task per chunk reads its scans, predicts p (or
   reads it from ``--probabilities``, or uses p = 0 / ground truth as the method requires)
   and builds a partial sparse map per grid method with the steps of a single-process run
   (:class:`~dynmap.pipeline.mapping.run.ScanStep`) into a
   :class:`~dynmap.pipeline.mapping.state.RunState`;
2. partial maps are merged by adding α and β in a **streaming tree reduction**: as soon as
   ``fan_in`` partials of the same kind are ready, a merge task sums them into one, which goes
   back into the pool; no task ever holds more than ``fan_in`` partials, and only the last
   merge of a shard holds the whole (shard of the) map (:class:`~dynmap.mapping.parts.
   GridPart`). Ground truth, IoU, timings and counters are merged the same way
   (:meth:`RunState.merge`);
3. with ``shards`` > 1 every chunk splits its partial map by block
   (:func:`~dynmap.mapping.grid.block_shard`), shard k's pieces are summed by their own
   reduction tree, and the last task of each tree writes ``maps/<method>/shard_KK.npz``; the
   static map's ``static_map.ply``/``.pcd`` is then streamed from the shard files one at a
   time (:func:`~dynmap.io.mapfiles.export_static_map_shards`), so no process holds the
   whole map. The finished state goes through the single-process results step
   (:func:`~dynmap.pipeline.mapping.results.write_results`): same scoring, same files.

Exactness: β and the all-static α are sums of whole numbers (exact in float32 up to 2^24 per
cell), so the ``all-static``, ``paper-static``, ``oracle`` (p ∈ {0, 1}) and ``em`` maps are
bit-identical to a single process's; α of maps with fractional p (``dynmap``, ``paper``)
and the tracked p sums differ in the last bits (float32 sums in another order). The cell sets
are identical. Ground truth and IoU are integer counts: identical.

EM on shards (:func:`em_sharded`) is bit-identical to EM on the merged map: cells are
independent and only the stopping round is global (see :mod:`~dynmap.pipeline.distributed.
shards`).

Peers (OctoMap, DUFOMap) are sequential by nature (each update depends on the state left by
the previous scans, and their state lives in C++ objects that cannot be summed): they run in
**one Ray task over the whole sequence**, beside the chunk tasks, and their static cells are
scored with the merged ground truth. Expect that task to set the run's wall time when peers
are asked for.

Fault tolerance: chunk, merge and finishing tasks are retried by Ray when their worker dies
(``max_retries``); a retried chunk is redone from its scans, so the merged map is still
exact. A task that raises (bad data) is not retried: the run stops with that error.

Cluster use: every node needs dynmap installed (same version) and sees ``cfg.data`` and
``out`` at the same paths (a shared file system): chunk tasks read scans and write
``probabilities/`` and pictures, shard reducers write ``maps/``. Checkpoints / ``--resume``
are not used with Ray (a failed worker is retried instead; a failed driver loses the run).

This package imports Ray when it runs something; nothing else in dynmap imports it unless
asked for Ray.
"""


from dynmap.pipeline.distributed.engine import run_maps_ray, run_pipeline_ray, run_sequences_ray
from dynmap.pipeline.distributed.predict import predict_ray
from dynmap.pipeline.distributed.session import RayOptions, default_chunk_size, ray_session
from dynmap.pipeline.distributed.shards import (
    em_rounds,
    em_sharded,
    load_sharded_map,
    shard_files,
)

__all__ = [
    "RayOptions",
    "default_chunk_size",
    "em_rounds",
    "em_sharded",
    "load_sharded_map",
    "predict_ray",
    "ray_session",
    "run_maps_ray",
    "run_pipeline_ray",
    "run_sequences_ray",
    "shard_files",
]

"""A synthetic LiDAR world with exact ground truth, written in the real datasets' formats.

* :mod:`~dynmap.sim.shapes`: primitives (boxes, vertical cylinders, ellipsoids, triangles,
  group boxes) and painted, textured ground patches; :mod:`~dynmap.sim.materials`:
  reflectance model; :mod:`~dynmap.sim.meshes`: lofted bodies, wheels, tubes.
* :mod:`~dynmap.sim.raycast`: numba ray caster with a uniform 2D grid and group boxes;
  :class:`~dynmap.sim.raycast.PlacedShape` casts rays at a shape in any rigid pose.
* :mod:`~dynmap.sim.objects`: movable objects (:func:`~dynmap.sim.objects.object_shape` for
  putting them into other scans), buildings, poles, signs; built from
  :mod:`~dynmap.sim.vehicles` (curved car bodies), :mod:`~dynmap.sim.people` (jointed
  limbs), :mod:`~dynmap.sim.vegetation` (leaf clusters), :mod:`~dynmap.sim.clutter` (street
  furniture) and :mod:`~dynmap.sim.roads` (surfaces, markings, kerbs).
* :mod:`~dynmap.sim.trajectory`: smooth paths and motion profiles.
* :mod:`~dynmap.sim.world`, :mod:`~dynmap.sim.scenes`: the world and the seeded scene
  builders (``parking-lot``, ``street``, ``demo``).
* :mod:`~dynmap.sim.lidar`: the spinning LiDAR (any :class:`~dynmap.sensors.SensorModel`),
  with :mod:`~dynmap.sim.calibration`: what KITTI's HDL-64E does (each laser's intensity
  response and elevation, the car's self-occlusion), fitted on real scans.
* :mod:`~dynmap.sim.camera`: KITTI-like calibration and ``label_2`` boxes.
* :mod:`~dynmap.sim.realism`: statistics to compare with real KITTI scans, and the fits.

Files are written by :func:`dynmap.pipeline.simulate.simulate`.
"""

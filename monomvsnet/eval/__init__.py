"""Evaluation: the DTU point-cloud protocol (:mod:`.dtu`), depth-map metrics (:mod:`.depth`), Tanks and
Temples packaging and offline scoring (:mod:`.tanks`), ETH3D (:mod:`.eth3d`), and the point-cloud
primitives of the DTU protocol (:mod:`.pointcloud`)."""

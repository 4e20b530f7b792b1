"""Evaluation: the DTU point-cloud protocol (:mod:`.dtu`), depth-map metrics (:mod:`.depth`) and the
point-cloud primitives they share with fusion (:mod:`.pointcloud`)."""

"""Evaluation: the DTU point-cloud protocol (:mod:`.dtu`), depth-map metrics (:mod:`.depth`), Tanks and
Temples packaging and offline scoring (:mod:`.tanks`), and the point-cloud primitives that DTU evaluation
shares with fusion (:mod:`.pointcloud`)."""

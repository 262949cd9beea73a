"""Exports of a VO run for the tools used next: a COLMAP text model (:mod:`vo.export.colmap`), a
nerfstudio / instant-ngp ``transforms.json`` (:mod:`vo.export.nerfstudio`), the pose graph as g2o
(:mod:`vo.export.g2o`), and the run's frame list that lets ``vo export-poses`` work from a run folder alone
(:mod:`vo.export.runinfo`)."""

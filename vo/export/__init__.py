"""The outputs of a run: the Rerun recording (:mod:`vo.export.recording`), poses as MCAP for Foxglove and ROS
tools (:mod:`vo.export.mcap`), the evaluation figures (:mod:`vo.export.plots`), and exports for the tools used
next: a COLMAP text model (:mod:`vo.export.colmap`), a nerfstudio / instant-ngp ``transforms.json``
(:mod:`vo.export.nerfstudio`), the pose graph as g2o (:mod:`vo.export.g2o`), landmarks
(:mod:`vo.export.landmarks`), and the run's frame list that lets ``vo export-poses`` work from a run folder alone
(:mod:`vo.export.runinfo`)."""

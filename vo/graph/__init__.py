"""The back-end: the GTSAM pose graph the windows' relative poses become (``posegraph``) and each edge's error
against ground truth (``edge_errors``)."""

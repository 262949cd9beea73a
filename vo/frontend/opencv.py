"""The classical window estimator (OpenCV and PoseLib): feature tracks, robust two-view geometry,
triangulation and PnP. The implementation lives in the modules beside this one; this one keeps the public names."""

from vo.frontend.geometry import GeometrySolver
from vo.frontend.tracks import FeatureKind, TrackerConfig
from vo.frontend.window import TrackWindowEstimator, WindowConfig

OpenCVWindowEstimator = TrackWindowEstimator

__all__ = ["FeatureKind", "GeometrySolver", "OpenCVWindowEstimator", "TrackWindowEstimator", "TrackerConfig",
           "WindowConfig"]

"""The classical front-end, stage by stage: feature tracks (``tracks``, ``xfeat``), two-view and absolute
geometry (``geometry``), the window estimator built on them (``window``), local bundle adjustment (``bundle``),
the plain frame-to-frame baseline it is measured against (``baseline``), and the public names the runner
imports (``opencv``)."""

"""Satellite cameras: RPC models, local frames, fitted pinholes, bundle adjustment.

Modules: :mod:`~o2g_warp.sat.rpc` (RPC projection and localisation, our own
implementation), :mod:`~o2g_warp.sat.io` (Sat-NeRF JSON, GeoTIFF RPC tags, radiometry),
:mod:`~o2g_warp.sat.fit` (pinhole fit per image), :mod:`~o2g_warp.sat.bundle` (SIFT tie
points and adjustment), :mod:`~o2g_warp.sat.scene` (the ``cameras`` stage), and
:mod:`~o2g_warp.sat.config` (:class:`~o2g_warp.sat.config.CamerasConfig`).
"""

"""Helpers shared by the test modules, imported the same way everywhere: ``from support.X import ...``
(pytest puts ``test/`` on ``sys.path`` through ``test/conftest.py``).

``kls_io_helpers`` (tiny bags with known content), ``rclpy_standin`` (rclpy-shaped message
classes), ``jacobian_checks`` (a residual block's Jacobians against central differences),
``live_streams`` (feeding the live calibrators in stamp order), ``meshes`` (boxes with known
geometry).  The synthetic runs with exact truth live in :mod:`kls_fusion.sim` (the benches use
them too).
"""

"""The interactive viewer: ``gvio serve`` (viser 3D scene + FastAPI JSON API on one port).

Modules: ``serve`` (the sub-command), ``server`` (FastAPI app and the viser websocket proxy),
``replay`` (replay clock, engine, session/worker), ``scene`` (viser scene and GUI), ``api``
(routes under /api), ``state`` (shared state behind one lock), ``exports`` / ``export_formats``.
"""

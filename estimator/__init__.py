"""gvio estimator: a pure library (typed measurements in, typed results out).

It never imports the app, viser, fastapi, mcap or touches the file system.
"""

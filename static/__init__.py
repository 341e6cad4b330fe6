"""The viewer's assets (``gvio.static``): served under ``/static`` by ``gvio serve``."""

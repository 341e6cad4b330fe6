"""The bundled sample drive (``gvio.sample_data``): ``sample.mcap``, the log every command uses
when none is given, and ``sample.yaml``, the simulator settings that made it."""

"""File formats read and written: BOP datasets (`bop`), CNOS detections (`cnos`), MegaPose-GSO as hosted by BOP
(`megapose_gso`), MegaPose's gso_1M (`gso_1m`), the GSO models both of those read (`gso_models`), the scene
records and tar shards they share (`records`), and the prepared training shards and banks (`shards`). Imports
nothing else of `datasets`."""

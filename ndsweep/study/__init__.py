"""The study layer: study files, the sweep, Parquet results and their pictures.

The public names are re-exported by `ndsweep`; this package imports nothing itself, so
that loading one module of it does not load the rest."""

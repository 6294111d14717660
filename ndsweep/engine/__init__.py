"""The engine layer: integration with event-based contact switches, the energy stop,
threshold searches, the lane pool, the batched engine and time series.

The public names are re-exported by `ndsweep`; this package imports nothing itself, so
that loading one module of it does not load the rest."""

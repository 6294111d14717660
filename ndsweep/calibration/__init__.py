"""The calibration layer: measured-data files, predictions, fits, model choice, synthetic
campaigns and reports.

The public names are re-exported by `ndsweep`; this package imports nothing itself, so
that loading one module of it does not load the rest."""

"""The engine layer: integration with event-based contact switches, the energy stop,
threshold searches, the lane pool, the batched engine and time series.

The public names are re-exported by `ndsweep`. Loading this layer configures JAX and
equinox first (`ndsweep.configure`'s defaults, unless it was called already); it imports
none of its modules itself, so loading one of them does not load the rest."""

from ..config import ensure_configured

ensure_configured()

"""One router per resource: health, metrics, models, streams, frames, state, viewer."""

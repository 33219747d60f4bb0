//! Golden fixtures for the Gaze-DETR engine.

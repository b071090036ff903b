"""Place-recognition methods (O-CNN and baselines) and their learning."""

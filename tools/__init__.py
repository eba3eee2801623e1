"""Post-processing: figures and reports built from a run's recorded history."""

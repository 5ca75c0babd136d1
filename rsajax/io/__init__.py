"""File formats: atomic writes, the .npz model files, orbax training checkpoints, the
paper's release importer."""

"""Import models from other code bases (the paper's PyTorch release: :mod:`rsajax.interop.rsa`)."""

"""Package data: the built-in SMPL-format body (``builtin_body.npz``) and its licence notes."""

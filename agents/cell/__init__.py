"""A whole cell: the launcher and runner of its processes, experiments, security, view health."""

"""Synthetic KITTI-format world: routes with revisits (and, later, rendering)."""

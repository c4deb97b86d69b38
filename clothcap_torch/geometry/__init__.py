"""Geometry on meshes: closest points (compiled BVH), topology helpers."""

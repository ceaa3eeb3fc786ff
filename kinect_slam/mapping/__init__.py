"""Maps built from keyframes at their latest poses, in the z-up map frame.

mapper (the threaded keeper of the map) -> octree (OctoMap through pyoctomap, the only module
that imports it; octree_native: the fast insertion helper) -> grid (2D occupancy grid) ->
planning (A*); floor (the floor plane and the map frame on it); dense (coloured cloud and mesh);
export (the map files of a run folder). Imports nothing from frontend or backend.
"""

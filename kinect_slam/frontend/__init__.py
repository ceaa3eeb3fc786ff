"""Front end: one frame against the map it is tracked in.

features (ORB, SIFT, own SURF in surf) -> matching -> ransac (closed-form rigid fit) ->
reprojection (motion-only refinement) -> registration (GICP on depth clouds) -> odometry (the
tracker that chains them and picks keyframes). Imports nothing from backend or mapping.
"""

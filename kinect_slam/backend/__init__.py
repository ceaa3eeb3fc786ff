"""Back end: keyframes against each other.

place_recognition (bag of words) -> loop_closure (candidates, geometric verification,
consistency) -> pose_graph (GTSAM, the only module that imports gtsam). Uses the front end's
matching and registration to verify loops; imports nothing from mapping.
"""

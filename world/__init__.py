"""The synthetic nuScenes-format driving world (docs/WORLD.md).

Modules: ``town`` (road network, lanes, crossings, sidewalks, vector map), ``sim`` (agents,
IDM + pure-pursuit traffic, the ego route), ``render`` (OpenCV six-camera renderer), ``generate``
(``generate_world(out_dir, scenes, seed, ...) -> Path``, the nuScenes v1.0 writer), ``show``
(``uniad world show``), ``bench`` and ``cli``.
"""

"""The procedural street world that renders the bundled dataset ``data_small/`` (numpy + OpenCV).

No relocalization dataset can be downloaded here, so tcref makes its own, as the paper
used CARLA: a seeded town, the same route driven under six conditions, traffic that
differs between drives, a stereo rig whose pair gives depth by semi-global matching.
Read in this order:

- ``road``       the street: centre line, lanes, markings, the driven path
- ``world``      the static town: buildings, trees, lamps (Cityscapes labels)
- ``textures``   tileable noise, facades drawn with OpenCV
- ``traffic``    cars and pedestrians, moving
- ``conditions`` time of day and weather as numbers
- ``rig``        the stereo camera and the traversals' poses ``T_w_c``
- ``shapes``     planes, boxes, cylinders, ellipsoids and the ray caster
- ``shading``    materials, light, shadows, fog, sky
- ``render``     one view: colour, exact depth, labels
- ``stereo``     sensor noise, ``cv2.StereoSGBM``, depth at the output resolution
- ``pairs``      triplets {r0, r1, q} and pairs from the poses
- ``writer``     the whole dataset on disk (``readme`` fills in its README)
- ``cli``        ``python -m tcref make-data``

Conventions: world frame x east, y north, z up (metres, road at z = 0); camera frame
as OpenCV (x right, y down, z forward); ``T_w_c`` maps camera points to the world;
pixel centres at integers; depth along the optical axis, 0 = invalid.
"""

"""Dataparsers for the paper's datasets: ``replica-data`` (the NICE-SLAM Replica release) and ``ovs3d-data``
(3D-OVS, LLFF layout). The ``*_format`` modules read the files without nerfstudio; the ``*_dataparser`` modules
wrap them in nerfstudio's DataParser API and are registered through ``nerfstudio.dataparser_configs``.
"""

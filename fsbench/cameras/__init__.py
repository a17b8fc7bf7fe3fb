"""Cameras of a nuScenes dataroot: their geometry (:mod:`~fsbench.cameras.geometry`), a strict
reader of the key-frame images and calibrations of any dataroot (:mod:`~fsbench.cameras.reader`),
and the renderer of ``fsbench synth --cameras`` (:mod:`~fsbench.cameras.render`, with
:mod:`~fsbench.cameras.scenery` and :mod:`~fsbench.cameras.appearance`)."""

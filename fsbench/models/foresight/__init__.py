"""ForeSight (ICCV 2025) in torch, StreamPETR-style: tensor modules with shapes in their docstrings,
config objects, losses and targets apart from the network. Its modules: ``config``, ``memory``
(the joint streaming memory queue), ``scene_encoder`` (perception tokens), ``detection_decoder``,
``anchors`` and ``forecast_decoder``, ``targets``, ``losses``, ``pe``, ``data`` (streaming clips), and the
assembled ``model`` (``ForeSight``, ``ForeSightConfig``, ``load_preset``; JSON presets in ``presets/``) with
its frame loss ``loss`` (docs/foresight.md)."""

"""ForeSight (ICCV 2025) in torch, StreamPETR-style: tensor modules with shapes in their docstrings,
config objects, losses and targets apart from the network. What exists so far: ``config``, ``memory``
(the joint streaming memory queue), ``targets``, ``losses``, ``pe``,
``anchors`` and ``forecast_decoder`` (docs/foresight.md)."""

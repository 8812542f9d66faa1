"""ispa's pose library: the render-and-compare loop and everything it needs.

Geometry and μ-law bins, templates and meshes, the offscreen renderer, preprocessing, the
ONNX networks and model sets, the aligner and its :class:`~ispa_pose.loop_settings.LoopSettings`,
part transfer and the reliability model. It imports no grpc, protobuf, pydantic or
prometheus (``make lint``), and importing it has no side effects and never imports torch.
"""

"""ispa serving side: geometry, templates, rendering, the refinement loop and the gRPC server.

Importing this package has no side effects and never imports torch.
"""

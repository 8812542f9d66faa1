"""ispa's gRPC service: sessions, batching, metrics, settings and the servicer around
:mod:`ispa_pose`'s loop.

Importing this package has no side effects and never imports torch.
"""

"""Deployment-time steering: the steered VLA and its gate, the steering proxy, the openpi server
command (``vlasteer serve-vla``) and the latency recorder (E6)."""

"""OpenAI-compatible chat endpoints, shared by the VLM narrator and the LLM perturber."""

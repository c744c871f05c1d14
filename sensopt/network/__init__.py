"""The network model: layer records (float64) and the Network they form, read from state
dicts, torch modules (torch.fx), ONNX files and the seed's student architectures."""

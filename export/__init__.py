"""Writers for USD, glTF and ONNX (installed as ``o2g_warp.export``)."""

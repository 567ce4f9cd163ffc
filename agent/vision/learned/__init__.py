"""The learned rotated-box detector (`[detector] kind = "learned"`).

- `rectify`: the ArUco-rectified, isotropic view of the workspace the network sees.
- `decode`: heatmap peaks -> rotated boxes, rotated NMS (pure numpy).
- `runner`: the ONNX model under onnxruntime (one thread), its metadata checked at start.
- `refine`: each box refined on the image edges inside it, posed in the workspace frame.
- `detector`: all of it, per frame, for `agent.vision.pipeline`.
- `net`, `data`, `train`: training only (torch, the `[train]` extra), never imported at run time.
"""

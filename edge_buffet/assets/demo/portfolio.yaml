# The bundled demo buffet: {big, small} x {RGB, lidar}, trained on the synthetic world
# (see MODEL_CARD.md). Names match the Jetson AGX Xavier profile's detectors, so the
# paper's timings apply: the big models block 3 frames at 10 Hz, the small ones none.
schema: edge-buffet-portfolio/1
classes: [car, pedestrian, cyclist]
detectors:
  - {name: resnet50-fpn-rgb, modality: rgb, kind: onnx, model: resnet-rgb.onnx, options: {score_threshold: 0.05}}
  - {name: resnet50-fpn-lidar, modality: lidar, kind: onnx, model: resnet-lidar.onnx, options: {score_threshold: 0.05}}
  - {name: fbnet-rgb, modality: rgb, kind: onnx, model: fbnet-rgb.onnx, options: {score_threshold: 0.05}}
  - {name: fbnet-lidar, modality: lidar, kind: onnx, model: fbnet-lidar.onnx, options: {score_threshold: 0.05}}

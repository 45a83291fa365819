# NVIDIA Titan X, the desktop GPU the paper compares with: Faster R-CNN ResNet-50-FPN
# takes 80 ms per frame (paper introduction). Nothing else about it is in the paper.
#
# ASSUMED: every number except the ResNet-50-FPN RGB mean of 80 ms (spreads, percentiles,
# FBNet times, lidar models, Q-network), chosen as plausible for a desktop GPU; each
# detector lists them under `assumed`.
schema: edge-buffet-profile/1
device:
  name: titan-x
  kind: gpu
  description: NVIDIA Titan X desktop GPU, ResNet-50-FPN time as reported in the Modality-Buffet paper
  provenance:
    type: recorded
    source: Dorka, Meyer, Burgard, Modality-Buffet for Real-Time Object Detection, Introduction
    assumed:
      - standard deviations, percentiles, min and max of every model
      - FBNet means and the lidar models' times
      - Q-network forward time
policy:
  summary: {mean: 0.5, std: 0.1, min: 0.4, p50: 0.5, p90: 0.6, p99: 0.8, max: 1.0, n: 0}
  assumed: [mean, std, min, p50, p90, p99, max]
detectors:
  fbnet-lidar:
    summary: {mean: 21.0, std: 2.0, min: 18.0, p50: 21.0, p90: 24.0, p99: 26.0, max: 28.0, n: 0}
    assumed: [mean, std, min, p50, p90, p99, max]
  fbnet-rgb:
    summary: {mean: 20.0, std: 2.0, min: 17.0, p50: 20.0, p90: 23.0, p99: 25.0, max: 27.0, n: 0}
    assumed: [mean, std, min, p50, p90, p99, max]
  resnet50-fpn-lidar:
    summary: {mean: 81.0, std: 4.0, min: 74.0, p50: 81.0, p90: 86.0, p99: 91.0, max: 95.0, n: 0}
    assumed: [mean, std, min, p50, p90, p99, max]
  resnet50-fpn-rgb:
    summary: {mean: 80.0, std: 4.0, min: 73.0, p50: 80.0, p90: 85.0, p99: 90.0, max: 94.0, n: 0}
    assumed: [std, min, p50, p90, p99, max]

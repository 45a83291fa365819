# NVIDIA Jetson AGX Xavier: the device of the paper (Dorka, Meyer, Burgard,
# "Modality-Buffet for Real-Time Object Detection").
#
# What the paper states: Faster R-CNN with ResNet-50-FPN takes 340 ms per frame on the
# Xavier (introduction; Fig. 2 shows the mean over the test set with a standard-deviation
# bar), the lidar models time "almost identical" to the RGB ones, and the FBNet model
# "can reliably predict every frame" at 10 Hz "even if the variance in inference time is
# incorporated" (< 100 ms). Table II: FBNet Lidar 0, FBNet RGB 0, ResNet50 FPN Lidar 3,
# ResNet50 FPN RGB 3 blocked frames at 10 Hz.
#
# ASSUMED (not in the paper, chosen to agree with its text and Table II): every number
# except the ResNet-50-FPN RGB mean of 340 ms. The standard deviations, percentiles,
# minima and maxima, the FBNet means, the +2 ms of the lidar models and the Q-network's
# forward time are assumptions; each detector lists them under `assumed`. No samples:
# `sampled` mode draws from a lognormal fitted to mean and std.
schema: edge-buffet-profile/1
device:
  name: jetson-agx-xavier
  kind: jetson
  description: NVIDIA Jetson AGX Xavier (512-core Volta GPU), timings as reported in the Modality-Buffet paper
  provenance:
    type: recorded
    source: Dorka, Meyer, Burgard, Modality-Buffet for Real-Time Object Detection, Introduction and Fig. 2
    assumed:
      - standard deviations, percentiles, min and max of every model
      - FBNet means (the paper only says < 100 ms reliably at 10 Hz)
      - lidar models 1-2 ms slower than RGB ("almost identical")
      - Q-network forward time (the paper calls it negligible)
policy:
  summary: {mean: 2.0, std: 0.3, min: 1.6, p50: 2.0, p90: 2.4, p99: 3.0, max: 3.5, n: 0}
  assumed: [mean, std, min, p50, p90, p99, max]
detectors:
  fbnet-lidar:
    summary: {mean: 63.0, std: 7.0, min: 51.0, p50: 62.0, p90: 72.0, p99: 81.0, max: 89.0, n: 0}
    input_size: [1280, 1920]
    assumed: [mean, std, min, p50, p90, p99, max]
  fbnet-rgb:
    summary: {mean: 62.0, std: 7.0, min: 50.0, p50: 61.0, p90: 71.0, p99: 80.0, max: 88.0, n: 0}
    input_size: [1280, 1920]
    assumed: [mean, std, min, p50, p90, p99, max]
  resnet50-fpn-lidar:
    summary: {mean: 342.0, std: 12.0, min: 317.0, p50: 340.0, p90: 358.0, p99: 374.0, max: 387.0, n: 0}
    input_size: [1280, 1920]
    assumed: [mean, std, min, p50, p90, p99, max]
  resnet50-fpn-rgb:
    summary: {mean: 340.0, std: 12.0, min: 315.0, p50: 338.0, p90: 356.0, p99: 372.0, max: 385.0, n: 0}
    input_size: [1280, 1920]
    assumed: [std, min, p50, p90, p99, max]

# The KITTI 2-detector buffet, mirroring the paper's 2-model ablation (Table V): the
# recorded camera detector RRC takes the role of ResNet50-FPN RGB and the recorded lidar
# detector PointRCNN that of FBNet lidar.
#
# ASSUMED: all numbers. No run times are recorded with the KITTI detections; RRC gets the
# Jetson AGX Xavier profile's ResNet-50-FPN RGB timing (340 ms mean, 3 blocked frames at
# 10 Hz) and PointRCNN its FBNet lidar timing (< 100 ms, 0 blocked frames), as in the
# paper's ablation. They are not measurements of RRC or PointRCNN.
schema: edge-buffet-profile/1
device:
  name: kitti-buffet
  kind: jetson
  description: KITTI recorded detectors with the paper's Jetson AGX Xavier timings (assumed)
  provenance:
    type: recorded
    source: timings of profiles/jetson-agx-xavier.yaml (Modality-Buffet paper, Fig. 2 and Table II)
    assumed:
      - RRC times like the paper's ResNet-50-FPN RGB on the Xavier
      - PointRCNN times like the paper's FBNet lidar on the Xavier
policy:
  summary: {mean: 2.0, std: 0.3, min: 1.6, p50: 2.0, p90: 2.4, p99: 3.0, max: 3.5, n: 0}
  assumed: [mean, std, min, p50, p90, p99, max]
detectors:
  rrc:
    summary: {mean: 340.0, std: 12.0, min: 315.0, p50: 338.0, p90: 356.0, p99: 372.0, max: 385.0, n: 0}
    assumed: [mean, std, min, p50, p90, p99, max]
  pointrcnn:
    summary: {mean: 63.0, std: 7.0, min: 51.0, p50: 62.0, p90: 72.0, p99: 81.0, max: 89.0, n: 0}
    assumed: [mean, std, min, p50, p90, p99, max]

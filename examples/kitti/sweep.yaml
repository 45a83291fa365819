# The KITTI experiment of run.sh as one sweep file:
#   edge-buffet train --sweep examples/kitti/sweep.yaml --out build/kitti-sweep [--engine ray]
#   edge-buffet evaluate --table build/kitti-table.npz --profile kitti-buffet \
#       --sequences 0007,0008,0009,0010 --sweep build/kitti-sweep
# 5 learners x 3 IoU settings = 15 trials (run folders build/kitti-sweep/NAME), each the
# `train` run of run.sh with the same options; the best of each setting by validation AP
# goes to build/kitti-sweep/best/policy-SETTING.onnx (exported with --safe). The table is
# run.sh's (it builds it from ../shared/data/kitti-tracking). Paths are relative to this file.
table: ../../build/kitti-table.npz
profile: kitti-buffet
train_sequences: ["0000", "0001", "0002", "0003", "0004"]  # fixed before any training
val_sequences: ["0005", "0006"]  # 0007-0010 are only evaluated (quoted: YAML reads 0005 as 5)
grid:
  iou: [coco, 0.5, 0.7]
trials:
  - {name: rainbow-decision, observation: raster84, discount: decision, config: config.yaml}
  - {name: rainbow-frame, observation: raster84, discount: frame, config: config.yaml}
  - {name: rainbowall, observation: raster84+state-noimage, learner: rainbow-all, steps: 30000, threads: 1}
  - {name: guided-rollout, observation: raster84+state-noimage, learner: guided, target: rollout, threads: 1}
  - {name: guided-oracle, observation: raster84+state-noimage, learner: guided, target: oracle, threads: 1}

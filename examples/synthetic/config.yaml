# Agent settings of the committed synthetic Rainbow runs (edge-buffet train --config this file).
# A reduced budget: 20k steps instead of the paper's 300k, the paper's schedule scaled to it.
steps: 20000
learning_starts: 1500
eps_start: 1.0
eps_end: 0.01
eps_steps: 20000
target_every: 550
update_every: 4
batch_size: 32
gamma: 0.99
n_step: 3
atoms: 51
lr: 6.25e-05
adam_eps: 0.00015
buffer: 300000
hidden: 512
eval_every: 5000
seed: 0
threads: 1
precision: float32

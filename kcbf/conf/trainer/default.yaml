# Training of learned dictionaries (dictionary=neural | eigenfunction), kcbf/koopman/trainer.py.
# Each step fits A in closed form on the batch; loss = multi-step state error over the horizon + penalties.
epochs: 60            # the whole cosine schedule runs (patience = epochs): Dubins neural k = 16, 3 seeds,
                      # 0.060 mm in ~30 s; 150 epochs, patience 25 stopped at a high lr (0.076 / 0.074 / 0.26)
batch_size: 64        # trajectories per step (0: all)
window_starts: null   # multi-step windows per trajectory and step, at random starts shared by the batch
                      # (null: every start); the head is fitted on all the batch's snapshot pairs either way
lr: 5.0e-3            # Adam
lr_schedule: cosine   # cosine (to 2% of lr at the last epoch) | constant
weight_decay: 0.0
grad_clip: 1.0        # max gradient norm per step (null: none); keeps Adam's moments sane after a bad first batch
patience: 60          # early stopping: epochs without a relative validation improvement of min_delta
min_delta: 1.0e-3
val_fraction: 0.2     # of the training trajectories, held out for early stopping (split by trajectory)
ridge: 1.0e-8         # Tikhonov weight per snapshot pair of the head, in training and in the final refit
eigen_weight: 10.0    # eigenfunction dictionary: weight of the residual psi(x+) - Lambda psi(x) (per-feature RMS)
stability:            # linear hinge on the dynamic part A' of A (the constant's eigenvalue 1 removed); the best
                      # epoch is chosen among those whose A' meets the target, when any does
  kind: radius        # radius: ||A'^m||_F^(1/m) >= rho(A') (m = 2^log2_power); norm: ||A'||_2
  target: 1.001       # Dubins: every stopped state is an equilibrium, so rho(A') = 1 is the truth; 0.1% slack
  weight: 0.1         # 0 disables it
  log2_power: 12      # m = 4096: the estimate is within ~0.2% of rho even with eigenvalues clustered at 1
lipschitz:            # hinge penalty on the certified network Lipschitz product L_N
  target: 50.0
  weight: 1.0e-4      # 0 disables it
resume: false         # continue from <run>/trainer/last.pt (the run folder keeps trainer/ and tb/; any other
                      # output of the earlier run still needs overwrite=true)
log_every: 10         # epochs between empirical Lipschitz estimates (TensorBoard)
plot_coords: [0, 1]   # state coordinates of the predicted-vs-true figure
threads: 1            # torch CPU threads while training (small tensors: 1 is fastest and robust to a busy machine)

# TD3-PIRL (issues 13, 23): an actor over the system's control box and twin critics
# Q([h, x, a]) trained on the TD data term and, as the physics term, the chain's Bellman
# residual (learn/bellman.py, as DQN-PIRL's pirl_bellman) at points (n dt, x) with a control
# drawn uniformly from the box; target-policy smoothing, delayed actor updates. The rest
# (learning rates and their cosine decay, replay, batches, the epsilon-uniform exploration
# schedule) as the tuned DQN-PIRL default `pirl`. The TD3 keys not set here keep their
# defaults (pirl_cli/config.py AlgorithmConfig): actor_lr 1e-3, policy_delay 2, explore_noise
# 0.2 (Gaussian exploration std, a fraction of the box's half-width), target_noise 0.2 and
# target_noise_clip 0.5 (target-policy smoothing), target_levels null (about 11 grid actions:
# 11 on one input, 3 x 3 on two), pde_action actor, presquash_max 3.0, actor_greedy 0 (kappa of
# the actor's pull toward the grid's best control for Q_1; learn/td3.py, docs/systems/ABLATION.md),
# actor_states data (the actor's loss on the replay sample; data_bellman: and on the Bellman points).
#
# Issue 23's defaults (docs/systems/controls/ABLATION.md; tuning seeds 0-15 on interval with
# control noise c = 2, seeds 0-3 on beard and planar): the shipped TD3 (the PDE at a* = pi(s),
# the boundary terms, clipped double-Q targets from the target actor, eta 1e-3) let its critic
# collapse to its own actor's value where controls add noise (interval c = 2: critic MSE 0.037,
# bias -0.19, policy 0.3654 against the 11-level optimum 0.4042 and the 5-action DQN's 0.3809).
# Each key below is one of the causes removed; together, on both 8-seed tuning sets: critic MSE
# < 0.0001, bias within +-0.003, policy gap <= 0.0002.
# The PDE (physics: pde, lam) and the boundary terms (mu) remain as options:
#   pirl train algorithm=td3_pirl algorithm.physics=pde algorithm.mu=1 algorithm.target_max=actor
defaults:
  - pirl
  - _self_
name: td3_pirl
family: td3
physics: bellman        # the chain's Bellman residual, not the PDE: where the per-step noise is
                        # large the continuous-time value is far below the chain's (issue 23:
                        # 0.04-0.18 against 0.41 on interval c = 2); the policy's largest lever
                        # (0.3654 -> 0.3896 on its own)
bellman_rule: cubature3 # along dC's face 2 (w - 1) nodes (the same as gauss_hermite for one noise
                        # column; 10 nodes instead of 25 per point for two): beard and planar
                        # cost 2.5x less per Bellman point
mu: 0.0                 # no boundary term beside the Bellman term: the chain needs no lateral
                        # condition (the Bellman targets never read the network outside C);
                        # with it the critic stayed biased (-0.05 to -0.07 on interval c = 2)
target_max: grid        # the TD and Bellman targets' a': the best of the smoothed target action
                        # and the grid (max over the box, QT-Opt-style), not the lagging actor's
target_q: mean          # the target twins' mean, not their min (or blend: target_q_blend min +
                        # the rest mean, docs/systems/ABLATION.md): the clipped double Q's underestimate
                        # compounds over 20 undiscounted steps (bias -0.15 -> -0.10 on its own)
clip_targets: true      # the target value clipped to [0, 1]: with the grid's max and the mean the
                        # critics read 1.05-1.1 where the probability is 1 (beard, planar)
eta: 5.0e-3             # the targets' soft update (every policy_delay = 2 updates, so half DQN's
                        # rate at 1e-3): at 1e-3 one of 8 members' critics still lagged at the end
                        # (critic 0.24 against 0.41; ensemble bias -0.031, seeds 8-15)
value: mean             # the value estimate Q(s, pi(s)): mean of the twins, or min. Measured
                        # (8 seeds 2000-2007 each, tau = 2, vs the DP over 11 levels): the
                        # members' median MSE 0.0116 / 0.0134 (mean / min) on beard, 0.0081 /
                        # 0.0085 on interval_noisy, 0.435 / 0.447 on planar; both are biased
                        # low, the mean less (-0.087 / -0.095 on beard); measured with the
                        # defaults before issue 23. Evaluation only (the targets: target_q).
presquash_penalty: 1.0  # beta of the actor's beta relu(|z| - z_max)^2 on its pre-squash output
                        # with z_max = presquash_max = 3 (the default): free while |z| <= 3
                        # (tanh(3) = 0.995: the box's edge stays reachable). Measured
                        # (seeds 0-3, K = 4, not reported): without it, planar's actors sat in a corner of the box (|z| of 5 to 16, tanh' ~ 0,
                        # no gradient back) and 1-2 of 4 interval_noisy members collapsed;
                        # with beta = 1 the members' critic MSE vs the DP went 0.074 -> 0.0070
                        # (interval_noisy) and 0.48 -> 0.34 (planar), the members' median
                        # policy gap on planar 0.51 -> 0.22; the ensemble gaps moved 0.0053 ->
                        # 0.021 (interval_noisy; 20 paths per state, standard error ~0.008) and
                        # 0.081 -> 0.080 (planar).

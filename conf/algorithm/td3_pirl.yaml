# TD3-PIRL (issue 13): an actor over the system's control box, twin critics Q([h, x, a]) with
# the PDE residual (a* = pi(s) held constant) and the boundary conditions on actions drawn from
# the box; target-policy smoothing, clipped double-Q targets, delayed actor updates. The rest
# (learning rates and their cosine decay, replay, batches, the epsilon-uniform exploration
# schedule, lam, mu, 128 PDE points) as the tuned DQN-PIRL default `pirl`. The TD3 keys not
# set here keep their defaults (pirl_cli/config.py AlgorithmConfig): actor_lr 1e-3,
# policy_delay 2, explore_noise 0.2 (Gaussian exploration std, a fraction of the box's
# half-width), target_noise 0.2 and target_noise_clip 0.5 (target-policy smoothing),
# target_q min (the TD target's Qhat(s', a'): the twins' min, clipped double Q, TD3),
# presquash_max 3.0.
defaults:
  - pirl
  - _self_
name: td3_pirl
family: td3
value: mean             # the value estimate Q(s, pi(s)): mean of the twins, or min. Measured
                        # (8 seeds 2000-2007 each, tau = 2, vs the DP over 11 levels): the
                        # members' median MSE 0.0116 / 0.0134 (mean / min) on beard, 0.0081 /
                        # 0.0085 on interval_noisy, 0.435 / 0.447 on planar; both are biased
                        # low, the mean less (-0.087 / -0.095 on beard). Evaluation only: the
                        # TD targets always take the min (clipped double Q).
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

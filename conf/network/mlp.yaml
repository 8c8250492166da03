# Q-network: [h, x] -> Q(s, a) for every action. Paper: 3 hidden layers of 32, tanh.
hidden: [32, 32, 32]
activation: tanh    # tanh | sin | softplus (needs a second derivative for the PDE loss)
normalize_inputs: false  # true: map [0, tau] x omega_P (and the control box) onto [-1, 1]
                         # per input, folded into the first layer (pirl_cli.model.InputMap)

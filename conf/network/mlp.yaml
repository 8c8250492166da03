# Q-network: [h, x] -> Q(s, a) for every action. Paper: 3 hidden layers of 32, tanh.
hidden: [32, 32, 32]
activation: tanh    # tanh | sin | softplus (needs a second derivative for the PDE loss)

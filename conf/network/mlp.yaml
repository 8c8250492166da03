# Q-network: [h, x] -> Q(s, a) for every action. The paper's: 3 hidden layers of 32, tanh,
# inputs as they are -- the schema's defaults (pirl_cli/config.py NetworkConfig: hidden,
# activation, normalize_inputs, periodic_inputs, with what each means), so this preset sets
# nothing. Override them as network.hidden=[64,64,64], network.activation=sin,
# network.normalize_inputs=true, network.periodic_inputs=true.

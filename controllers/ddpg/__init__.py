"""The DDPG controller (paper Sec. III-B) and its MG-ASTGCN graph encoder (Sec. III-A).

- :mod:`.config`: ``DDPGConfig``, the hyperparameters (Table tab:parameters) and every
  deviation from Algorithm algo:ddpg; the reward scale of Eq. reward_func.
- :mod:`.networks`: input normalisation, actor, critic (Eq. critic_net), the ``Policy`` that ships.
- :mod:`.agent`: ``DDPGAgent``, Algorithm algo:ddpg (Eqs. critic_net_update, policy_gradient).
- :mod:`.policyfile`: policy files (safetensors), the shipped policies.
- :mod:`.controller`: ``DDPGController``, the ``ddpg`` controller (``twin.controllers.ddpg.agent:
  DDPGController``, the alias's path, names the same class).
- :mod:`.astgcn`, :mod:`.stblock`: the encoder (Eq. output_ASTGCN) and its ST components.
- :mod:`.buffer`, :mod:`.hourstate`: the replay buffer; Z_t, the state's current-hour part.

The measurements and reasons behind the choices: docs/ddpg.md, docs/astgcn.md.
"""

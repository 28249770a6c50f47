"""Discrete actions on the continuous coverage env, so that a shield can filter them.

The discrete-action variant of the env (`CoverageConfig.action_type="discrete"`) turns
an index per agent into the acceleration `CoverageEnv.action_table[index]` inside the
env, where no transform can see it. A CBF shield filters accelerations, so a
discrete-action learner behind the shield acts on the *continuous* env through
`DiscreteActions`, placed after the shield in the env's transforms: the policy writes
the index, this transform turns it into the same acceleration the discrete env would
integrate, and the shield then filters that acceleration. The root of the rollout keeps
the index the policy chose (TorchRL applies inverse transforms to a copy), which is what
a Q-learning loss needs; the executed action is the shield's
`("next", "agents", "action_safe")`.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.data import Categorical, Composite
from torchrl.envs import Transform

__all__ = ["DiscreteActions"]


class DiscreteActions(Transform):
    """Index per agent -> the acceleration `table[index]` (the env's `action_table`).

    Args:
        table: `[n_actions, 2]` accelerations (`CoverageEnv.action_table`).
        action_key: the action entry (an index `[..., N]` on the way in, an
            acceleration `[..., N, 2]` for the transforms before this one and the env).

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from safe_coverage.envs import CoverageEnv
        >>> base = CoverageEnv(num_envs=2, seed=0)
        >>> env = TransformedEnv(base, DiscreteActions(base.action_table))
        >>> env.full_action_spec["agents", "action"].n
        9
        >>> env.rand_step(env.reset())["next", "agents", "observation"].shape
        torch.Size([2, 4, 79])
    """

    def __init__(self, table: Tensor, action_key: tuple[str, ...] = ("agents", "action")) -> None:
        table = torch.as_tensor(table)
        if table.dim() != 2 or table.shape[-1] != 2 or table.shape[0] < 1 \
                or not bool(torch.isfinite(table).all()):
            raise ValueError(f"table: a finite [n_actions, 2] tensor of accelerations, "
                             f"got shape {tuple(table.shape)}")
        super().__init__(in_keys=[], out_keys=[], in_keys_inv=[action_key],
                         out_keys_inv=[action_key])
        self.action_key = action_key
        self.register_buffer("table", table.clone())

    @property
    def n_actions(self) -> int:
        return int(self.table.shape[0])

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        index = tensordict.get(self.action_key)
        if index.is_floating_point() or bool(((index < 0) | (index >= self.n_actions)).any()):
            raise ValueError(f"{self.action_key}: expected integer indices in [0, {self.n_actions}), "
                             f"got {index.dtype} {tuple(index.shape)}")
        tensordict.set(self.action_key, self.table[index.long()])
        return tensordict

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        input_spec = input_spec.clone()
        key = ("full_action_spec", *self.action_key)
        spec = input_spec[key]
        if spec.shape[-1] != 2:
            raise ValueError(f"DiscreteActions needs a continuous [..., N, 2] {self.action_key} "
                             f"spec (CoverageConfig.action_type='continuous'), got {spec.shape}")
        input_spec[key] = Categorical(self.n_actions, shape=spec.shape[:-1], device=spec.device,
                                      dtype=torch.int64)
        return input_spec

"""The robust-RL line's released HalfCheetah agents (ATLA_robust_RL's PPO, SA-PPO, ATLA-PPO and their LSTM versions;
WocaR-RL's WocaR-PPO), read as data behind the agent interface eval.py drives.

    python eval.py model-atla-lstm-sappo-halfcheetah.model --protocol robust-rl --adversary A.pt
    python adversary.py --victim model-atla-lstm-sappo-halfcheetah.model

A released file is a torch.save'd dict: `policy_model` and `val_model` (state dicts), `envs` (a pickle of the authors'
env wrappers, whose first holds the observation filter) and optimizer states. The pickle names classes of the
authors' code, gym and mujoco-py. Nothing of them is imported or run: the file is read with
torch.load(weights_only=True), which builds only what is allowed by name, and each foreign class is mapped to an
inert stand-in (INERT) that keeps the state it is given. A file that asks for any other global is refused in one
line. Of the env wrappers only the filter's running statistics are used: the policy sees
clip((x - mean) / (sqrt(var) + 1e-8), -10, 10), var = S / (n - 1), frozen. The MLP policy is two tanh layers of 64
and a linear mean; the LSTM policy a linear embedding (no activation), one LSTM layer of 64 and a linear mean, its
state zero at an episode's start; the value network has the same body with its own weights (and its own LSTM).
The agents were trained on HalfCheetah-v2 (MuJoCo 1.5); here they run on HalfCheetah-v5, the mean action clipped to
[-1, 1] by the env, as their authors evaluated them (--deterministic).
"""
import io

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.distributions import Normal

import plumbing

ALGO = "released"
ENV_ID = "HalfCheetah-v5"
FOREIGN = ("policy_gradients.custom_env.Env", "policy_gradients.torch_utils.ZFilter",
           "policy_gradients.torch_utils.RunningStat", "policy_gradients.torch_utils.Identity",
           "policy_gradients.torch_utils.RewardFilter", "gym.wrappers.time_limit.TimeLimit",
           "gym.envs.mujoco.half_cheetah.HalfCheetahEnv", "gym.spaces.box.Box")


class Inert:
    """What a foreign object becomes: the state the pickle gives it, nothing else (no method of the original)."""

    def __init__(self, *args, **kwargs):
        self.args = args

    def __setstate__(self, state):
        self.state = state


INERT = {name: type(name.rsplit(".", 1)[1], (Inert,), {"__module__": __name__}) for name in FOREIGN}


def inert(*args):  # numpy's random-state constructors: the envs' generators are not needed
    return Inert()


def allowed_globals():
    """Every global a released file may name, each as (what it becomes, the name in the file) or itself."""
    dtypes = [type(np.dtype(t)) for t in (np.float64, np.float32, np.int64, np.int32, np.uint32, np.bool_)]
    return [*((cls, name) for name, cls in INERT.items()), *INERT.values(), Inert, inert,
            (inert, "numpy.random._pickle.__randomstate_ctor"), (inert, "numpy.random._pickle.__bit_generator_ctor"),
            (np._core.multiarray._reconstruct, "numpy.core.multiarray._reconstruct"),  # numpy 1's names, numpy 2's
            (np._core.multiarray.scalar, "numpy.core.multiarray.scalar"), np._core.multiarray._reconstruct,
            np._core.multiarray.scalar, np.ndarray, np.dtype, *dtypes]


def read(path, data=None):
    """The file's dict, read as data (from its bytes, if read already); one line and exit 2 if it is not a released
    agent or asks for more."""
    try:
        with torch.serialization.safe_globals(allowed_globals()):
            released = torch.load(path if data is None else io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as e:
        unsupported = "Unsupported global: GLOBAL "
        asked = str(e).split(unsupported)[-1].split(" ")[0] if unsupported in str(e) else None
        plumbing.fail(f"{path}: " + (f"its pickle asks for {asked}, which a released agent does not need: refused"
                                     if asked else f"not a readable released agent ({type(e).__name__})"))
    if not isinstance(released, dict) or not {"policy_model", "val_model", "envs"} <= set(released):
        plumbing.fail(f"{path}: not a released agent (no policy_model, val_model and envs)")
    return released


def observation_filter(released, path):
    """(mean, var) of the first env's ZFilter, var = S / (n - 1)."""
    try:
        stat = released["envs"][0].state["state_filter"].state["rs"].state
        count, mean, sum_sq = int(stat["_n"]), np.asarray(stat["_M"], np.float64), np.asarray(stat["_S"], np.float64)
    except (AttributeError, IndexError, KeyError, TypeError) as e:
        plumbing.fail(f"{path}: its envs hold no observation filter ({type(e).__name__})")
    if count < 2 or mean.shape != sum_sq.shape:
        plumbing.fail(f"{path}: its observation filter holds {count} observations")
    return torch.as_tensor(mean, dtype=torch.float32), torch.as_tensor(sum_sq / (count - 1), dtype=torch.float32)


class Agent(nn.Module):
    """A released policy and value behind eval.py's interface. recurrent: the LSTM version, whose features are the
    policy LSTM's output and the value LSTM's side by side (the state holds both: (1, B, 2 * hidden))."""

    def __init__(self, obs_mean, obs_var, act_dim, recurrent, hidden=64):
        super().__init__()
        obs_dim = obs_mean.shape[0]
        self.obs_dim, self.act_dim, self.recurrent, self.hidden = obs_dim, act_dim, recurrent, hidden
        self.register_buffer("obs_mean", obs_mean)
        self.register_buffer("obs_var", obs_var)
        if recurrent:
            self.policy_embedding, self.value_embedding = nn.Linear(obs_dim, hidden), nn.Linear(obs_dim, hidden)
            self.policy_lstm, self.value_lstm = nn.LSTM(hidden, hidden), nn.LSTM(hidden, hidden)
            self.policy_out = nn.Linear(hidden, act_dim)
        else:
            self.policy_body = nn.ModuleList([nn.Linear(obs_dim, hidden), nn.Linear(hidden, hidden)])
            self.value_body = nn.ModuleList([nn.Linear(obs_dim, hidden), nn.Linear(hidden, hidden)])
            self.policy_out = nn.Linear(hidden, act_dim)
        self.value_out = nn.Linear(hidden, 1)
        self.log_std = nn.Parameter(torch.zeros(act_dim))

    def normalize(self, obs_raw):  # the authors' ZFilter, frozen
        return torch.clamp((obs_raw - self.obs_mean) / (torch.sqrt(self.obs_var) + 1e-8), -10.0, 10.0)

    def zero_state(self, batch):
        width = 2 * self.hidden if self.recurrent else 1
        return torch.zeros(1, batch, width), torch.zeros(1, batch, width)

    def step_lstm(self, obs_norm, state, episode_start):
        """The MLP's features are the normalized observation; the LSTM version's, both LSTMs' outputs, each from its
        own half of the state, zeroed where an episode starts."""
        if not self.recurrent:
            return obs_norm, state
        keep = (1.0 - episode_start).view(1, -1, 1)
        h, c = state[0] * keep, state[1] * keep
        half = self.hidden
        policy, (h_pi, c_pi) = self.policy_lstm(self.policy_embedding(obs_norm).unsqueeze(0),
                                                (h[..., :half].contiguous(), c[..., :half].contiguous()))
        value, (h_v, c_v) = self.value_lstm(self.value_embedding(obs_norm).unsqueeze(0),
                                            (h[..., half:].contiguous(), c[..., half:].contiguous()))
        return torch.cat([policy[0], value[0]], -1), (torch.cat([h_pi, h_v], -1), torch.cat([c_pi, c_v], -1))

    def action_dist(self, features):
        if self.recurrent:
            mean = self.policy_out(features[:, :self.hidden])
        else:
            x = features
            for layer in self.policy_body:
                x = torch.tanh(layer(x))
            mean = self.policy_out(x)
        return Normal(mean, self.log_std.exp().expand_as(mean))

    def get_value(self, features):
        if self.recurrent:
            return self.value_out(features[:, self.hidden:]).squeeze(-1)
        x = features
        for layer in self.value_body:
            x = torch.tanh(layer(x))
        return self.value_out(x).squeeze(-1)


def mapped_state_dict(policy, value, recurrent):
    """The authors' weight names -> ours."""
    ours = {"log_std": policy["log_stdev"]}
    if recurrent:
        for net, weights in (("policy", policy), ("value", value)):
            ours.update({f"{net}_embedding.weight": weights["embedding_layer.weight"],
                         f"{net}_embedding.bias": weights["embedding_layer.bias"],
                         **{f"{net}_lstm.{k}": weights[f"lstm.{k}"] for k in ("weight_ih_l0", "weight_hh_l0",
                                                                             "bias_ih_l0", "bias_hh_l0")}})
        ours.update({"policy_out.weight": policy["output_layer.weight"],
                     "policy_out.bias": policy["output_layer.bias"]})
    else:
        for net, weights in (("policy", policy), ("value", value)):
            for i in (0, 1):
                ours.update({f"{net}_body.{i}.weight": weights[f"affine_layers.{i}.weight"],
                             f"{net}_body.{i}.bias": weights[f"affine_layers.{i}.bias"]})
        ours.update({"policy_out.weight": policy["final_mean.weight"], "policy_out.bias": policy["final_mean.bias"]})
    ours.update({"value_out.weight": value["final.weight"], "value_out.bias": value["final.bias"]})
    return ours


def load_agent(path, released=None):
    """(Agent, the checkpoint eval.py reads: algo, env_id, args) of a released file."""
    released = read(path) if released is None else released
    policy, value = released["policy_model"], released["val_model"]
    recurrent = "lstm.weight_ih_l0" in policy and "lstm.weight_ih_l0" in value
    obs_mean, obs_var = observation_filter(released, path)
    try:
        agent = Agent(obs_mean, obs_var, policy["log_stdev"].shape[0], recurrent)
        agent.load_state_dict({k: torch.as_tensor(v, dtype=torch.float32) for k, v in
                               mapped_state_dict(policy, value, recurrent).items()} | dict(agent.named_buffers()))
    except (KeyError, RuntimeError, AttributeError) as e:
        plumbing.fail(f"{path}: its weights do not fit a released MLP or LSTM agent ({type(e).__name__})")
    # what eval.py takes as the training setting: the robust-RL protocol's, which these agents were measured under
    checkpoint = {"algo": ALGO, "env_id": ENV_ID, "args": {"eps": 0.15, "attack_space": "normalized", "p_attack": 1.0,
                                                           "recurrent": recurrent}}
    return agent.eval(), checkpoint

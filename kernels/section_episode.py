"""A whole deterministic episode of the section under a small two-head MLP policy, in one launch.

The per-iteration evaluation of a section policy (train/ppo/device_eval.py) deploys a few
sections, one per evaluation friction, for 300 control steps. Stepped from Python every control
step is a few dozen tiny launches (the policy's layers, the command, the section kernel, the
records); here one thread per section runs the episode: at each control step

1. the observation (phi, phidot and, where the actor sees it, t), normalized;
2. the policy's deterministic command: a shared layer, a mean head and a std head of two
   layers each with their output activations, and the expected applied command
   E[clip(a, 0, 1)] of a ~ N(mean, std) (envs/actor.py);
3. the section's control period under u_max clip(command, 0, 1) (kernels/section.py's
   control_step, the step kernel's own arithmetic);
4. the record: phi and phidot after the step, the command, the latch flag.

The policy enters as plain weights (`TwoHeadPolicy`), views of the live network's memory. Its
arithmetic is float32, as torch's, summed in another order: an episode matches the stepped one to
float32 rounding, not bit for bit.
"""

import functools

import warp as wp

from kernels import section

# activations and output activations, as the struct's ints
ACTIVATIONS = {"tanh": 0, "elu": 1, "relu": 2}
OUTPUTS = {"tanh_scaled": 0, "softplus": 1}


@wp.struct
class TwoHeadPolicy:
    """The actor's weights (each Linear's weight [out, in] and bias) and constants."""

    obs_mean: wp.array(dtype=wp.float32)  # the observation normalizer's mean and std (rsl-rl's
    obs_std: wp.array(dtype=wp.float32)  # EmpiricalNormalization: (x - mean) / (std + eps))
    obs_eps: wp.float32
    normalize: int
    w_shared: wp.array2d(dtype=wp.float32)
    b_shared: wp.array(dtype=wp.float32)
    w_mean1: wp.array2d(dtype=wp.float32)
    b_mean1: wp.array(dtype=wp.float32)
    w_mean2: wp.array2d(dtype=wp.float32)
    b_mean2: wp.array(dtype=wp.float32)
    w_std1: wp.array2d(dtype=wp.float32)
    b_std1: wp.array(dtype=wp.float32)
    w_std2: wp.array2d(dtype=wp.float32)
    b_std2: wp.array(dtype=wp.float32)
    activation: int  # ACTIVATIONS
    mean_output: int  # OUTPUTS
    mean_scale: wp.float32
    std_output: int
    std_scale: wp.float32
    std_min: wp.float32  # the distribution's std range
    std_max: wp.float32


@wp.func
def activate(z: wp.float32, kind: int) -> wp.float32:
    if kind == 0:
        return wp.tanh(z)
    if kind == 1:
        if z > wp.float32(0.0):
            return z
        return wp.exp(z) - wp.float32(1.0)
    return wp.max(z, wp.float32(0.0))


@wp.func
def output_activation(z: wp.float32, kind: int, scale: wp.float32) -> wp.float32:
    if kind == 0:  # envs.actor.ScaledTanh
        return scale * (wp.tanh(z) + wp.float32(1.0))
    if z > wp.float32(20.0):  # torch's Softplus: linear above its threshold
        return z
    return wp.log(wp.float32(1.0) + wp.exp(z))


@wp.func
def normal_cdf(x: wp.float32) -> wp.float32:
    return wp.float32(0.5) * (wp.float32(1.0) + wp.erf(x * wp.float32(0.7071067811865476)))


@wp.func
def normal_pdf(x: wp.float32) -> wp.float32:
    return wp.exp(wp.float32(-0.5) * x * x) * wp.float32(0.3989422804014327)


@wp.func
def expected_clipped(mean: wp.float32, std_in: wp.float32) -> wp.float32:
    """E[clip(X, 0, 1)] for X ~ N(mean, std) (envs.actor.expected_clipped)."""
    std = wp.max(std_in, wp.float32(1e-6))
    alpha = -mean / std
    beta = (wp.float32(1.0) - mean) / std
    return (
        mean * (normal_cdf(beta) - normal_cdf(alpha))
        + std * (normal_pdf(alpha) - normal_pdf(beta))
        + (wp.float32(1.0) - normal_cdf(beta))
    )


@functools.cache
def make_episode_kernel(dtype, n_obs: int, shared_dim: int, head_dim: int):
    """The episode kernel for the section's scalar type and the actor's widths (the policy is
    float32). The widths are compile-time constants: every layer's loop is unrolled and the
    shared layer's output stays in registers (a GPU thread runs the episode's 300 steps in
    sequence, so each step's latency is the kernel's time)."""
    k = section.make_kernels(dtype)
    obs_vec = wp.types.vector(length=n_obs, dtype=wp.float32)
    hidden_vec = wp.types.vector(length=shared_dim, dtype=wp.float32)

    if n_obs == 3:  # the actor sees t (the env's t_s: float32 steps times the period)

        @wp.func
        def observe(phi: wp.float32, phidot: wp.float32, t: wp.float32) -> obs_vec:
            return obs_vec(phi, phidot, t)

    else:

        @wp.func
        def observe(phi: wp.float32, phidot: wp.float32, t: wp.float32) -> obs_vec:
            return obs_vec(phi, phidot)

    @wp.func
    def head(
        pol: TwoHeadPolicy,
        w1: wp.array2d(dtype=wp.float32),
        b1: wp.array(dtype=wp.float32),
        w2: wp.array2d(dtype=wp.float32),
        b2: wp.array(dtype=wp.float32),
        z: hidden_vec,
    ) -> wp.float32:
        """One head's pre-activation output from the shared layer's z."""
        out = b2[0]
        for h in range(head_dim):
            acc = b1[h]
            for s in range(shared_dim):
                acc += w1[h, s] * z[s]
            out += w2[0, h] * activate(acc, pol.activation)
        return out

    @wp.func
    def command(pol: TwoHeadPolicy, obs: obs_vec) -> wp.float32:
        """The policy's deterministic command for one observation."""
        x = obs
        if pol.normalize != 0:
            for j in range(n_obs):
                x[j] = (obs[j] - pol.obs_mean[j]) / (pol.obs_std[j] + pol.obs_eps)
        z = hidden_vec()
        for s in range(shared_dim):
            acc = pol.b_shared[s]
            for j in range(n_obs):
                acc += pol.w_shared[s, j] * x[j]
            z[s] = activate(acc, pol.activation)
        mean = output_activation(
            head(pol, pol.w_mean1, pol.b_mean1, pol.w_mean2, pol.b_mean2, z), pol.mean_output, pol.mean_scale
        )
        std = output_activation(
            head(pol, pol.w_std1, pol.b_std1, pol.w_std2, pol.b_std2, z), pol.std_output, pol.std_scale
        )
        return expected_clipped(mean, wp.clamp(std, pol.std_min, pol.std_max))

    @wp.kernel(module="unique", module_options={**section._KERNEL_OPTIONS, "max_unroll": max(64, shared_dim, head_dim)})
    def episode_kernel(
        p_shared: k.Params,
        friction_nms: wp.array(dtype=dtype),
        m_0: wp.array(dtype=dtype),
        m_1: wp.array(dtype=dtype),
        m_2: wp.array(dtype=dtype),
        dc_diag_nms: wp.array(dtype=dtype),
        phi0_rad: wp.array(dtype=dtype),
        u_max_nm: dtype,
        pol: TwoHeadPolicy,
        # records: phi, phidot (steps + 1, envs), the command u/u_max and the latch flag (steps, envs)
        phi_out: wp.array2d(dtype=dtype),
        phidot_out: wp.array2d(dtype=dtype),
        command_out: wp.array2d(dtype=wp.float32),
        latched_out: wp.array2d(dtype=wp.int32),
        # the state at the episode's end (the env's arrays: its latch record)
        phi_rad: wp.array(dtype=dtype),
        phidot_rad_s: wp.array(dtype=dtype),
        latched: wp.array(dtype=wp.int32),
        step_count: wp.array(dtype=wp.int32),
        t_latch_s: wp.array(dtype=dtype),
        phidot_latch_rad_s: wp.array(dtype=dtype),
    ):
        i = wp.tid()
        p = k.env_params(p_shared, i, m_0, m_1, m_2, dc_diag_nms)
        c = friction_nms[i]
        x = phi0_rad[i]
        v = dtype(0.0)
        done = int(0)
        t_latch = dtype(-1.0)
        v_latch = dtype(0.0)
        phi_out[0, i] = x
        phidot_out[0, i] = v
        steps = command_out.shape[0]
        control_dt = wp.float32(p.control_dt)
        for s in range(steps):
            obs = observe(wp.float32(x), wp.float32(v), wp.float32(s) * control_dt)
            u_n = wp.clamp(command(pol, obs), wp.float32(0.0), wp.float32(1.0))
            command_out[s, i] = u_n
            if done == 0:
                x, v, done, t_latch, v_latch = k.control_step(
                    p, dtype(u_n) * u_max_nm, c, x, v, dtype(s) * p.control_dt
                )
            phi_out[s + 1, i] = x
            phidot_out[s + 1, i] = v
            latched_out[s, i] = done
        phi_rad[i] = x
        phidot_rad_s[i] = v
        latched[i] = done
        step_count[i] = steps
        t_latch_s[i] = t_latch
        phidot_latch_rad_s[i] = v_latch

    return episode_kernel


def run_episode(model, state, phi0_rad: wp.array, policy: TwoHeadPolicy, widths, records: dict) -> None:
    """One episode of every env of `model` from rest at phi0_rad, `state` left at its end.
    widths: the actor's (observation, shared layer, head); records: phi, phidot (steps + 1,
    envs), command, latched (steps, envs), Warp arrays of the kernel's types."""
    wp.launch(
        make_episode_kernel(model.dtype, *widths),
        dim=model.num_envs,
        inputs=[
            model.params(),
            model.friction_nms,
            *model.env_arrays(),
            phi0_rad,
            model.geometry.u_max_nm,
            policy,
            records["phi"],
            records["phidot"],
            records["command"],
            records["latched"],
            *state.arrays(),
        ],
        device=model.device,
    )

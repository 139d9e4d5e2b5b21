"""The device learner (train/ppo/device_ppo.py, device_loop.py, device_eval.py) against rsl-rl's own
iteration: on the CPU it computes the same numbers, bit for bit (the order of every operation is
rsl-rl's); its rollout and update read nothing back to the host; on CUDA its graphed iteration
equals rsl-rl's to float32 rounding (skipped without a GPU). The graph-safe envs' resets
(envs/reset_draws.py) are checked here too."""

import contextlib
import math

import pytest
import torch

from envs.cases import load_case
from envs.reset_draws import GatheredDraws, MaskedDraws
from envs.section_env import SectionDeployEnv
from train.commands import truss_train
from train.ppo.runner import NonFiniteError
from train.ppo.trainer import Trainer

CUDA = torch.cuda.is_available()


def trainer(tmp_path, name, learner, *extra, device="cpu", structure="section", case=("--case", "3")):
    args = ["--num-envs", "32", "--steps-per-env", "8", "--out", str(tmp_path / name), "--quiet"]
    args += ["--device", device, "--set", f'runner.learner="{learner}"', *extra]
    args += list(case)
    parsed = truss_train.build_parser().parse_args(args)
    s = truss_train.get_structure(structure)
    s.check_training_args(parsed)
    return Trainer(s, parsed)


@contextlib.contextmanager
def released(*trainers):
    try:
        yield
    finally:
        for t in trainers:
            t.run_dir.abandon()
            t.run_dir.release()


def losses_of(t):
    """The loss dicts the runner hands to rsl-rl's logger, one per iteration."""
    seen, log = [], t.runner.logger.log

    def record(**kw):
        seen.append({k: float(v) for k, v in kw["loss_dict"].items()} | {"lr": float(kw["learning_rate"])})
        return log(**kw)

    t.runner.logger.log = record
    return seen


def learn_both(a, b, iterations: int) -> None:
    """a's and b's runs from the same global RNG state (the policy's sampling draws from it)."""
    state = torch.get_rng_state()
    cuda = torch.cuda.get_rng_state_all() if CUDA else None
    a.runner.learn(iterations)
    torch.set_rng_state(state)
    if cuda is not None:
        torch.cuda.set_rng_state_all(cuda)
    b.runner.learn(iterations)


def assert_same_state(a, b, exact=True):
    # float32 rounding, not bitwise: a gradient that nearly cancels in its sum can take another sign
    # in another summation order, and Adam then moves that entry by up to a step the other way, so
    # each entry is held to 1e-3 of its tensor's largest
    compare = torch.equal if exact else (lambda x, y: torch.allclose(x, y, rtol=1e-3, atol=1e-3 * float(y.abs().max())))
    for name in ("actor", "critic"):
        sa, sb = getattr(a.runner.alg, name).state_dict(), getattr(b.runner.alg, name).state_dict()
        assert sa.keys() == sb.keys()
        for k in sa:
            assert compare(sa[k].cpu(), sb[k].cpu()), (name, k)
    oa, ob = a.runner.alg.optimizer.state_dict()["state"], b.runner.alg.optimizer.state_dict()["state"]
    for i in oa:
        for k in ("exp_avg", "exp_avg_sq", "step"):
            assert compare(oa[i][k].cpu().float(), ob[i][k].cpu().float()), (i, k)


def test_one_device_iteration_computes_rsl_rls_numbers_bit_for_bit_on_the_cpu(tmp_path):
    """Three iterations from the same seed (the adaptive rate moves, the cut first episodes end):
    the same weights, normalizers, Adam moments, learning rate, losses, episode returns and logs."""
    stock, device = trainer(tmp_path, "stock", "rsl-rl"), trainer(tmp_path, "device", "device")
    with released(stock, device):
        assert type(device.runner.alg).__name__ == "DevicePPO" and device.env.graph_safe
        assert type(stock.runner.alg).__name__ == "PPO" and not stock.env.graph_safe
        stock_losses, device_losses = losses_of(stock), losses_of(device)
        learn_both(stock, device, 3)
        assert_same_state(stock, device)
        assert stock_losses == device_losses and len(stock_losses) == 3
        assert len({d["lr"] for d in device_losses}) > 1, "the adaptive rate moved"
        assert list(stock.runner.logger.rewbuffer) == list(device.runner.logger.rewbuffer)
        assert list(stock.runner.logger.lenbuffer) == list(device.runner.logger.lenbuffer)
        assert len(stock.runner.logger.rewbuffer) > 0
        for name in ("phi", "phidot", "episode_length_buf", "friction"):
            assert torch.equal(getattr(stock.env, name), getattr(device.env, name)), name
        rows = [(tmp_path / n / "history.csv").read_text().splitlines() for n in ("stock", "device")]
        assert [r.split(",")[4] for r in rows[0]] == [r.split(",")[4] for r in rows[1]]  # mean_return


def test_a_device_checkpoint_resumes_in_rsl_rls_ppo_and_back(tmp_path):
    device, stock = trainer(tmp_path, "device", "device"), trainer(tmp_path, "stock", "rsl-rl")
    with released(device, stock):
        device.runner.learn(2)
        saved = device.runner.alg.save()
        assert isinstance(saved["optimizer_state_dict"]["param_groups"][0]["lr"], float)
        stock.runner.alg.load(saved, None, strict=True)
        assert stock.runner.alg.learning_rate == float(device.runner.alg.learning_rate)
        again = trainer(tmp_path, "again", "device")
        with released(again):
            again.runner.alg.load(stock.runner.alg.save(), None, strict=True)
            assert isinstance(again.runner.alg.learning_rate, torch.Tensor)
            assert again.runner.alg.optimizer.param_groups[0]["lr"] is again.runner.alg.learning_rate
            assert float(again.runner.alg.learning_rate) == stock.runner.alg.learning_rate


class HostRead(AssertionError):
    pass


HOST_READS = ("item", "tolist", "numpy", "__bool__", "__int__", "__float__", "nonzero")
ORIGINAL = {n: getattr(torch.Tensor, n) for n in (*HOST_READS, "__getitem__", "__setitem__")}
MAKERS = {"tensor": torch.tensor, "as_tensor": torch.as_tensor}  # a tensor made of host data: a copy to the GPU
NORMAL = torch.normal


def _normal_without_tensor_std(*a, **k):
    std = k.get("std", a[1] if len(a) > 1 else None)
    if isinstance(std, torch.Tensor):
        raise HostRead("torch.normal with a tensor std (it checks std >= 0 on the host)")
    return NORMAL(*a, **k)


def _from_tensors_only(name):
    def f(data, *a, **k):
        if not isinstance(data, torch.Tensor):
            raise HostRead(f"torch.{name} of host data (a host-to-device copy)")
        return MAKERS[name](data, *a, **k)

    return f


def _masked(index) -> bool:
    parts = index if isinstance(index, tuple) else (index,)
    return any(isinstance(p, torch.Tensor) and p.dtype == torch.bool for p in parts)


def _refuse(name):
    def f(*a, **k):
        raise HostRead(name)

    return f


def _checked_get(self, index):
    if _masked(index):
        raise HostRead("boolean-mask indexing")
    return ORIGINAL["__getitem__"](self, index)


def _checked_set(self, index, value):
    if _masked(index):
        raise HostRead("boolean-mask assignment")
    return ORIGINAL["__setitem__"](self, index, value)


@contextlib.contextmanager
def host_reads(allowed: bool):
    """allowed False: every Python-level way of reading a tensor on the host, boolean-mask
    indexing (a nonzero on the host), a tensor made of host data (a copy to the device) and
    torch.normal's check of a tensor std raise HostRead: what would synchronize a GPU or break
    a CUDA graph's capture."""
    before = {n: getattr(torch.Tensor, n) for n in ORIGINAL}
    makers = {n: getattr(torch, n) for n in MAKERS}
    try:
        if allowed:
            for n, f in ORIGINAL.items():
                setattr(torch.Tensor, n, f)
            for n, f in MAKERS.items():
                setattr(torch, n, f)
        else:
            for n in HOST_READS:
                setattr(torch.Tensor, n, _refuse(n))
            torch.Tensor.__getitem__, torch.Tensor.__setitem__ = _checked_get, _checked_set
            for n in MAKERS:
                setattr(torch, n, _from_tensors_only(n))
            torch.normal = _normal_without_tensor_std
        yield
    finally:
        for n, f in before.items():
            setattr(torch.Tensor, n, f)
        for n, f in makers.items():
            setattr(torch, n, f)
        torch.normal = NORMAL


def no_host_reads():
    return host_reads(allowed=False)


@pytest.mark.parametrize(
    "structure, extra", [("section", ()), ("ring", ("--ring-control", "assets/ring-control/m24-damped.toml"))]
)
def test_the_device_rollout_and_update_read_nothing_back_to_the_host(tmp_path, structure, extra):
    """After one iteration (the allocations), a rollout (act, env step with its resets and
    draws, storage, episode records, returns) and an update (20 minibatches, the adaptive rate,
    the normalizers) of the section and of a residual ring controller over the governor."""
    t = trainer(tmp_path, "device", "device", *extra, structure=structure)
    with released(t):
        t.runner.learn(1)
        learner, optimizer = t.runner.device_learner, t.runner.alg.optimizer
        step = optimizer.step

        def cpu_adam_step(*a, **k):
            # torch's CPU Adam counts its steps in a CPU tensor; on CUDA the learner takes the
            # capturable Adam, whose count stays on the GPU
            with host_reads(allowed=True):
                return step(*a, **k)

        optimizer.step = cpu_adam_step
        with no_host_reads():
            learner.rollout()
            learner.update()
        optimizer.step = step
        t.runner.learn(1)  # and the loop goes on from there


def test_the_stock_step_reads_the_host_so_the_check_can_fail():
    env = SectionDeployEnv(load_case(3), 4, desync=True)
    with pytest.raises(HostRead), no_host_reads():
        for _ in range(400):
            env.step(torch.full((4, 1), 0.5))


def test_a_nan_in_the_device_rollout_stops_the_run_naming_env_and_step_as_rsl_rls_check(tmp_path):
    t = trainer(tmp_path, "nan", "device")
    with released(t):
        step, calls = t.env.step, []

        def poisoned(actions):
            obs, rew, dones, extras = step(actions)
            calls.append(1)
            if len(calls) == 1:  # the first step of the first iteration
                rew = rew.clone()
                rew[5] = math.nan
            return obs, rew, dones, extras

        t.env.step = poisoned
        with pytest.raises(NonFiniteError, match=r"non-finite reward nan in env 5 at iteration 0, step 0"):
            t.runner.learn(1)


def test_the_device_evaluation_gives_the_cpu_evaluations_verdict(tmp_path):
    """Eagerly on the CPU (the GPU replays the same episode as a graph): the live actor's
    deterministic command, the records and the verdict equal those of the exported module."""
    from train.ppo.device_eval import DeviceEvaluation

    t = trainer(tmp_path, "eval", "device")
    with released(t):
        t.runner.learn(2)
        evaluation = DeviceEvaluation(t, t.spec.evaluation_env(t, "cpu"), stream=None)
        evaluation.kernel = None  # the stepped episode (the section's own kernel is checked below)
        ours, theirs = evaluation.verdict(), t.evaluate_current()
        assert ours == theirs
        assert evaluation.verdict() == theirs  # a second episode from the start again
        with no_host_reads():  # the episode a CUDA graph holds
            evaluation.episode()


def test_a_ring_controllers_device_evaluation_gives_the_cpu_evaluations_verdict(tmp_path):
    from train.ppo.device_eval import DeviceEvaluation

    t = trainer(tmp_path, "ring", "device", "--ring-control", "assets/ring-control/m4-capstan.toml", structure="ring")
    with released(t):
        t.runner.learn(1)
        env = t.spec.evaluation_env(t, "cpu")
        assert env.num_envs == len(t.eval_frictions)
        evaluation = DeviceEvaluation(t, env, stream=None)
        assert evaluation.kernel is None  # a ring's episode is the graph's
        ours, theirs = evaluation.verdict(), t.evaluate_current()
        assert ours["score"] == theirs["score"] and ours["ensemble"] == theirs["ensemble"]
        with no_host_reads():
            evaluation.episode()


TIMED_CASE = "[variant.observation]\nactor_time = true\n"


@pytest.mark.parametrize("case", ["3", "8", "timed"])
def test_the_section_episode_kernel_deploys_as_the_stepped_episode_to_float32_rounding(tmp_path, case):
    """The evaluation's episode in one launch (kernels/section_episode.py: the actor's layers and
    the section in one thread per friction) against the stepped episode a CUDA graph holds: the same
    commands, trajectory, latch and rewards to float32 rounding, and the same verdict. Case 8's
    outputs are softplus; "timed" is case 3 with t in the actor's observation."""
    check_section_episode_kernel(tmp_path, case, "cpu")


@pytest.mark.skipif(not CUDA, reason="needs a CUDA GPU")
@pytest.mark.parametrize("case", ["3", "8"])
def test_the_section_episode_kernel_on_cuda_deploys_as_the_stepped_episode(tmp_path, case):
    check_section_episode_kernel(tmp_path, case, "cuda")


def check_section_episode_kernel(tmp_path, case, device):
    from train.ppo.device_eval import DeviceEvaluation

    flags = ("--case", case)
    if case == "timed":
        path = tmp_path / "timed.toml"
        path.write_text(open(load_case(3).source).read() + "\n" + TIMED_CASE)
        flags = ("--case-file", str(path))
    t = trainer(tmp_path, "kernel", "device", device=device, case=flags)
    with released(t):
        t.runner.learn(2)  # a trained normalizer and weights
        evaluation = DeviceEvaluation(t, t.spec.evaluation_env(t, device), stream=None)
        kernel = evaluation.kernel
        assert kernel is not None
        fused = evaluation.verdict()
        records = [x.clone() for x in (evaluation.phi, evaluation.phidot, evaluation.command, evaluation.reward)]
        evaluation.kernel = None
        stepped = evaluation.verdict()
        phi, phidot, command, reward = records
        assert torch.allclose(phi, evaluation.phi, atol=1e-5) and torch.allclose(phidot, evaluation.phidot, atol=1e-4)
        assert torch.allclose(command, evaluation.command, rtol=1e-5, atol=1e-9)
        assert torch.allclose(reward, evaluation.reward / evaluation.env.reward_scale, rtol=1e-5, atol=1e-4)
        for ours, theirs in zip(fused["deployments"], stepped["deployments"]):
            assert ours["latched"] == theirs["latched"]
            for key in ("t_latch_s", "latch_velocity_rad_s", "episode_return", "control_energy_j"):
                assert ours[key] == pytest.approx(theirs[key], rel=1e-4, abs=1e-6), key
        assert (fused["success"], fused["deadline_met"]) == (stepped["success"], stepped["deadline_met"])
        assert fused["score"] == pytest.approx(stepped["score"], rel=1e-4)
        t.runner.learn(1)  # the weights move in place, the normalizer's std is a new tensor
        evaluation.kernel = kernel
        evaluation.verdict()
        command = evaluation.command.clone()
        evaluation.kernel = None
        evaluation.verdict()
        assert torch.allclose(command, evaluation.command, rtol=1e-5, atol=1e-9)


def test_the_section_episode_kernel_leaves_what_it_cannot_run_to_the_graph(tmp_path):
    from rsl_rl.modules.distribution import HeteroscedasticGaussianDistribution

    from train.ppo.device_eval import SectionEpisodeKernel

    t = trainer(tmp_path, "fits", "device")
    with released(t):
        env, policy = SectionDeployEnv(load_case(3), 2, auto_reset=False), t.runner.alg.get_policy()
        assert SectionEpisodeKernel.for_(env, policy) is not None
        assert SectionEpisodeKernel.for_(env, torch.nn.Linear(2, 1)) is None  # not the paper's actor
        policy.distribution.__class__ = HeteroscedasticGaussianDistribution  # its command: the bare mean
        assert SectionEpisodeKernel.for_(env, policy) is None


# --- the graph-safe resets ------------------------------------------------------------------------
def test_masked_draws_write_where_done_and_keep_the_rest():
    done = torch.tensor([True, False, True, False])
    target = torch.arange(4.0)
    MaskedDraws(done).put(target, torch.tensor([10.0, 11.0, 12.0, 13.0]))
    assert target.tolist() == [10.0, 1.0, 12.0, 3.0]
    rows = torch.zeros(4, 3)
    MaskedDraws(done).put(rows, torch.tensor([1.0, 2.0, 3.0]))  # one row for every env
    assert rows.tolist() == [[1, 2, 3], [0, 0, 0], [1, 2, 3], [0, 0, 0]]
    gathered = torch.zeros(4, 3)
    GatheredDraws(done).put(gathered, torch.tensor([1.0, 2.0, 3.0]))
    assert torch.equal(rows, gathered)


def test_a_graph_safe_curriculum_draws_frictions_in_its_range_for_the_finished_envs_only():
    env = SectionDeployEnv(load_case(3), 256, graph_safe=True)
    env.set_friction_range(0.0005, 0.0015)
    before = env.friction.clone()
    done = torch.arange(256) % 2 == 0
    env._reset(done)
    assert torch.equal(env.friction[~done], before[~done])
    drawn = env.friction[done]
    assert float(drawn.min()) >= 0.0005 and float(drawn.max()) <= 0.0015 and float(drawn.std()) > 1e-4
    env.set_friction_range(0.002, 0.002)  # a captured step reads the range from the device
    env._reset(done)
    assert torch.allclose(env.friction[done], torch.full_like(drawn, 0.002))


@pytest.mark.skipif(not CUDA, reason="needs a CUDA GPU")
def test_the_graphed_iteration_on_cuda_equals_rsl_rls_to_float32_rounding(tmp_path):
    """Three iterations on CUDA: the device learner's (the first eager, then its CUDA graphs)
    against rsl-rl's eager ones from the same seed, to float32 rounding (fused Adam rounds its
    sums in another order than rsl-rl's foreach Adam)."""
    stock = trainer(tmp_path, "stock", "rsl-rl", device="cuda")
    device = trainer(tmp_path, "device", "device", device="cuda")
    with released(stock, device):
        stock_losses, device_losses = losses_of(stock), losses_of(device)
        learn_both(stock, device, 3)
        assert isinstance(device.runner.device_learner.rollout_graph, torch.cuda.CUDAGraph)
        assert isinstance(device.runner.device_learner.update_graph, torch.cuda.CUDAGraph)
        assert_same_state(stock, device, exact=False)
        for a, b in zip(stock_losses, device_losses):
            for k in a:
                assert a[k] == pytest.approx(b[k], rel=1e-3, abs=1e-6), k
        assert list(stock.runner.logger.rewbuffer) == pytest.approx(list(device.runner.logger.rewbuffer), rel=1e-4)


@pytest.mark.skipif(not CUDA, reason="needs a CUDA GPU")
def test_the_graphed_iteration_does_not_synchronize_the_gpu(tmp_path):
    t = trainer(tmp_path, "sync", "device", device="cuda")
    with released(t):
        t.runner.learn(2)  # eager, then captured
        learner = t.runner.device_learner
        torch.cuda.set_sync_debug_mode("error")
        try:
            learner.rollout_graph.replay()
            learner.update_graph.replay()
            t.device_evaluation.kernel.run(t.device_evaluation)  # the section's episode: one launch
        finally:
            torch.cuda.set_sync_debug_mode("default")

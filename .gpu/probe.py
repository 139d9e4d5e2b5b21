"""Feasibility probe: Warp kernels inside torch CUDA graphs, capturable Adam, per-phase timings."""
import time, statistics, torch, warp as wp, sys
sys.path.insert(0, ".")
torch.backends.cuda.matmul.allow_tf32 = False
dev = "cuda"
print("torch", torch.__version__, "warp", wp.__version__, torch.cuda.get_device_name())
def bench(fn, n=20):
    for _ in range(3): fn()
    torch.cuda.synchronize(); ts=[]
    for _ in range(n):
        t0=time.perf_counter(); fn(); torch.cuda.synchronize(); ts.append(time.perf_counter()-t0)
    return statistics.median(ts)
from envs.cases import load_case
from envs.section_env import SectionDeployEnv
from kernels import section
case = load_case(3)
for N in (4096, 65536):
    env = SectionDeployEnv(case, N, device=dev, desync=True)
    # 1. Warp step in a torch graph
    env.torque.fill_(0.05*env.geometry.u_max_nm)
    s = torch.cuda.Stream(); s.wait_stream(torch.cuda.current_stream())
    g = torch.cuda.CUDAGraph()
    ok = "?"
    try:
        with torch.cuda.stream(s):
            wp.set_stream(wp.stream_from_torch(s), device="cuda:0")
            section.step(env.model, env.state, env.control)
        torch.cuda.current_stream().wait_stream(s)
        with torch.cuda.graph(g):
            wp.set_stream(wp.stream_from_torch(torch.cuda.current_stream()), device="cuda:0")
            for _ in range(24):
                section.step(env.model, env.state, env.control)
        ok = "captured"
        phi_before = env.phi.clone(); g.replay(); torch.cuda.synchronize()
        ok += f", replay moved phi {float((env.phi-phi_before).abs().max()):.3g}"
        t_graph = bench(g.replay)
        wp.set_stream(wp.stream_from_torch(torch.cuda.current_stream()), device="cuda:0")
        t_eager = bench(lambda: [section.step(env.model, env.state, env.control) for _ in range(24)])
        print(f"N={N} warp-in-torch-graph: {ok}; 24 steps graph {t_graph*1e3:.3f} ms eager {t_eager*1e3:.3f} ms")
    except Exception as e:
        print(f"N={N} warp-in-torch-graph FAILED at {ok}: {type(e).__name__}: {e}")
    wp.set_stream(wp.stream_from_torch(torch.cuda.current_stream()), device="cuda:0")
    # 2. eager env step and act timings
    from rsl_rl.runners import OnPolicyRunner
    from train.run_config import rsl_rl_config
    from envs.cases import load_train_settings
    import io, contextlib
    cfg = rsl_rl_config(case, load_train_settings(), None)
    with contextlib.redirect_stdout(io.StringIO()):
        runner = OnPolicyRunner(env, cfg, log_dir=None, device=dev)
    alg = runner.alg
    obs = env.get_observations()
    a = alg.act(obs)
    t_step = bench(lambda: env.step(a))
    alg.transition.clear()
    def act_only():
        alg.act(obs); alg.transition.clear()
    with torch.inference_mode():
        t_act = bench(act_only)
    print(f"N={N} eager env.step {t_step*1e3:.3f} ms, alg.act {t_act*1e3:.3f} ms")
    # 3. captured act (inference) 
    try:
        static_obs = obs.clone()
        out = {}
        def act_cap():
            out["a"] = alg.actor(static_obs, stochastic_output=True)
            out["v"] = alg.critic(static_obs)
            out["lp"] = alg.actor.get_output_log_prob(out["a"])
        with torch.inference_mode():
            s.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(s):
                for _ in range(3): act_cap()
            torch.cuda.current_stream().wait_stream(s)
            ga = torch.cuda.CUDAGraph()
            with torch.cuda.graph(ga):
                act_cap()
        t_ga = bench(ga.replay)
        a1 = out["a"].clone(); ga.replay(); torch.cuda.synchronize()
        print(f"N={N} act graph {t_ga*1e3:.3f} ms (sampling differs per replay: {bool((a1!=out['a']).any())})")
    except Exception as e:
        print(f"N={N} act graph FAILED: {type(e).__name__}: {e}")
    # 4. minibatch update step graph with capturable Adam, tensor lr
    try:
        B = N*24//4
        params = list(dict.fromkeys(list(alg.actor.parameters())+list(alg.critic.parameters())))
        lr = torch.tensor(1e-3, device=dev)
        opt = torch.optim.Adam(params, lr=lr, capturable=True, fused=True)
        mb_obs = obs.clone().expand(24, N).reshape(-1)[:B].clone() if False else None
        ob = {k: torch.randn(B, v.shape[-1], device=dev) for k, v in obs.items()}
        from tensordict import TensorDict
        ob = TensorDict(ob, batch_size=[B], device=dev)
        act_b = torch.rand(B, 1, device=dev); adv = torch.randn(B, 1, device=dev); ret = torch.randn(B, 1, device=dev)
        oldlp = torch.randn(B, 1, device=dev)
        loss_acc = torch.zeros(3, device=dev)
        def mb():
            alg.actor(ob, stochastic_output=True)
            lp = alg.actor.get_output_log_prob(act_b)
            v = alg.critic(ob)
            ent = alg.actor.output_entropy
            ratio = torch.exp(lp - oldlp.squeeze(-1))
            s1 = -adv.squeeze(-1)*ratio; s2 = -adv.squeeze(-1)*torch.clamp(ratio, 0.8, 1.2)
            sl = torch.max(s1, s2).mean(); vl = (ret - v).pow(2).mean()
            loss = sl + vl - 0.005*ent.mean()
            opt.zero_grad(set_to_none=False); loss.backward()
            torch.nn.utils.clip_grad_norm_(alg.actor.parameters(), 1.0, foreach=True)
            torch.nn.utils.clip_grad_norm_(alg.critic.parameters(), 1.0, foreach=True)
            opt.step()
            loss_acc.add_(torch.stack([sl.detach(), vl.detach(), ent.mean().detach()]))
        t_mb_eager = bench(mb)
        s.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(s):
            for _ in range(3): mb()
        torch.cuda.current_stream().wait_stream(s)
        gm = torch.cuda.CUDAGraph()
        with torch.cuda.graph(gm):
            mb()
        t_mb = bench(gm.replay)
        print(f"N={N} minibatch B={B}: eager {t_mb_eager*1e3:.3f} ms, graph {t_mb*1e3:.3f} ms")
    except Exception as e:
        import traceback; traceback.print_exc()
        print(f"N={N} minibatch graph FAILED: {type(e).__name__}: {e}")
    # 5. randperm and custom generator in a graph
    try:
        gen = torch.Generator(device=dev).manual_seed(1)
        buf = torch.empty(N, device=dev)
        gr = torch.cuda.CUDAGraph()
        gr.register_generator_state(gen)
        perm = None
        s.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(s):
            torch.rand(N, generator=gen, out=buf); p0 = torch.randperm(N*24, device=dev)
        torch.cuda.current_stream().wait_stream(s)
        with torch.cuda.graph(gr):
            torch.rand(N, generator=gen, out=buf); perm = torch.randperm(N*24, device=dev)
        b1 = buf.clone(); p1 = perm.clone(); gr.replay(); torch.cuda.synchronize()
        print(f"N={N} generator+randperm graph: rand differs {bool((b1!=buf).any())}, perm differs {bool((p1!=perm).any())}")
    except Exception as e:
        print(f"N={N} generator/randperm graph FAILED: {type(e).__name__}: {e}")
    try:
        tc = torch.compile
        print("torch.compile present; dynamo import ok")
    except Exception as e:
        print("compile", e)

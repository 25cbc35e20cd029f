"""Fixed Heun steps of 0.1 against adaptive steps of at most 0.2 and 0.5, phi = 0.9,
gdot tau_d = 0.1, law (9), float64, N = 256, four seeds one by one, strain 2 (docs/ACCURACY.md,
"Adaptive steps"): which blow up, and how many steps the adaptive ones take."""
import numpy as np, warpfoam as wf
from warpfoam.config import AdaptiveConfig
specs=[wf.SystemSpec(n_bubbles=256, gas_fraction=0.9, seed=s, shear_rate=0.1) for s in range(4)]
sim=wf.Simulation.from_specs(specs, wf.EngineConfig(precision="float64", device="cpu", dt=0.02))
wf.equilibrate(sim, tolerance=1e-3, max_steps=20000, check_every=10, time_step=0.1, max_displacement=0.02)
st=sim.checkpoint_state()
for cfg in [wf.EngineConfig(precision="float64", device="cpu", dt=0.1),
            wf.EngineConfig(precision="float64", device="cpu", dt=0.2, integrator="adaptive", adaptive=AdaptiveConfig(tolerance=1e-3)),
            wf.EngineConfig(precision="float64", device="cpu", dt=0.5, integrator="adaptive", adaptive=AdaptiveConfig(tolerance=3e-3))]:
    for b in range(4):
        one={k:(v[b:b+1] if isinstance(v,np.ndarray) and v.shape[:1]==(4,) else v) for k,v in st.items()}
        one['positions']=st['positions'].reshape(4,-1,3)[b]; one['radii']=st['radii'].reshape(4,-1)[b]; one['n_systems']=np.int64(1)
        one['bubble_order']=(st['bubble_order'].reshape(4,-1)[b]-b*256)
        s=wf.Simulation.from_checkpoint_state(one, cfg); s.set_shear_rate(0.1)
        try:
            s.step(int(round(20/cfg.dt)))  # strain 2
            o=s.observe(); res=f"ok tau {-o['shear_stress'][0]:.4f} counts {s.adaptive.counts.tolist() if cfg.integrator=='adaptive' else ''}"
        except wf.BlowUpError as e:
            res="BLOWUP "+str(e)[:120]
        print(cfg.integrator, cfg.dt, b, res, flush=True)

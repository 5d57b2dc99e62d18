"""The paper's CFG-RL policy (§3.3) at CPU scale, as a lerobot 0.6.1 policy plugin named ``taco``.

    from tacodata.policy import train_policy, load_policy, load_sim_policy
    out = train_policy("runs/wipe/iter-1/train", "runs/wipe/pi1", steps=2000, guidance=1.5)
    policy = load_sim_policy(out)          # .reset(), .act(obs) -> (7,) float32 for tacodata.sim.deploy

``lerobot-train --policy.type=taco --policy.discover_packages_path=tacodata.policy`` finds it:
lerobot imports every submodule, and ``configuration_taco`` registers the type name. This package
itself imports nothing heavy until a name is asked for (the CLI checks its inputs first).
"""


def __getattr__(name):
    if name == "TacoConfig":
        from tacodata.policy.configuration_taco import TacoConfig

        return TacoConfig
    if name == "TacoPolicy":
        from tacodata.policy.modeling_taco import TacoPolicy

        return TacoPolicy
    if name == "train_policy":
        from tacodata.policy import training

        return getattr(training, name)
    if name in ("load_policy", "load_sim_policy", "SimPolicyAdapter"):
        from tacodata.policy import sim_adapter

        return getattr(sim_adapter, name)
    raise AttributeError(name)


__all__ = ["TacoConfig", "TacoPolicy", "load_policy", "load_sim_policy", "train_policy"]

import jax

# Two CPU devices, as `jaxdqn train` uses them: the actor on one, the learner on the other.
jax.config.update("jax_num_cpu_devices", 2)

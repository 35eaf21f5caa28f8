"""64-bit JAX, which the simulator needs (evogym computes in double precision).

    sim.enable_x64()      # or jax.config.update("jax_enable_x64", True), before any array

`import sim` leaves JAX's settings alone; `sim.build` (and so every env) raises `X64Error`
when 64-bit mode is off. The command-line entry points and gymnasium ids switch it on.
"""
import jax


class X64Error(RuntimeError):
    """The simulator was asked for a Model while JAX runs in 32-bit mode."""


def enable_x64() -> None:
    """Switch JAX to 64-bit mode for the whole process (do it before creating arrays)."""
    jax.config.update("jax_enable_x64", True)


def require_x64() -> None:
    """Raise `X64Error`, naming the line to add, unless JAX runs in 64-bit mode."""
    if not jax.config.jax_enable_x64:
        raise X64Error("jaxvox's simulator computes in float64, but JAX runs in 32-bit mode: "
                       "add `jax.config.update(\"jax_enable_x64\", True)` (or "
                       "`sim.enable_x64()`) at the start of your program, before any array "
                       "is created")

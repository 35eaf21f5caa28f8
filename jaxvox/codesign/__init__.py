"""Co-design on `jaxvox.rl`: run settings (`config`), bodies and GA operators (`structure`),
the population (`population`), controller inheritance (`inherit`), run folders
(`runfolder`), training a generation (`trainer`) and the generational loop (`loop`)."""

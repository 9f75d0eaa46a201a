"""A frozen copy of fusekin's numpy fusion filter as it was before the compiled kernels (main at 1e754cd:
src/fusekin/fusion/{moments,constraints,visibility,smoother,ukf,engine,reacquire,sigma_points}.py), the
baseline that bench/bench_fusion.py measures the kernels against in the same run. Not part of the
package and never imported by it; only the imports were changed (to this folder). Noise and motion
models are read through the package (fusekin.fusion.noise, fusekin.fusion.motion), as before.
"""

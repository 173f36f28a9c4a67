"""softrom.core: the numerics the offline stages and the online runtime share.

One implementation each: exact zero-order hold (:mod:`.zoh`), Riccati / LQR / observer
gains (:mod:`.riccati`), the piecewise-affine nearest-point map and rollout (:mod:`.pwa`),
reduced output maps (:mod:`.outputs`), the lifted Koopman model (:mod:`.koopman`), monomial
features (:mod:`.monomials`), the SSM model and its fit (:mod:`.ssm`), float64 products
with a float32 matrix (:mod:`.nnls`), and the declared config tables (:mod:`.schema`). It
imports neither the stages nor the pipeline.

Import the submodules directly (``from softrom.core.zoh import zoh``): a stage's cache key
covers exactly the code it imports, so this package re-exports nothing.
"""

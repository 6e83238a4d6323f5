"""numba's ``njit`` when numba is installed, else a no-op decorator.

numba earns its place in the real-time loop: the nonlinear plant needs an implicit (stiff)
step, and numpy's per-call overhead on 9-element arrays is far above the 50 us a 1 kHz step
at real-time factor 20 allows. The same functions run unchanged (about 100x slower) as plain
Python where numba is missing, so results never depend on whether it is there.
"""
try:
    from numba import njit as _njit

    HAVE_NUMBA = True

    def njit(function):
        # numpy error model: a blow-up gives inf/nan (caught as non-finite), not an exception
        return _njit(cache=True, error_model='numpy')(function)
except ImportError:  # pragma: no cover - exercised only on machines without numba
    HAVE_NUMBA = False

    def njit(function):
        return function

"""The paper's method, Ikemoto & Ushio (2019), and nothing else (it imports no other wing, only
:mod:`chaos_naf.base`, the ground floor: argument checks, atomic files, the version).

=====================  ================================================================
module                 paper
=====================  ================================================================
``systems``            Eq. 1 (the controlled map), Eq. 15–17 (Gumowski–Mira)
``region``             Sec. II, Eq. 2–5 and 18: fixed-point estimate and the region D
``reward``             Eq. 6 and 19–21
``task``               Algorithm 1 line 4: system, region and reward from a configuration
``network``            Fig. 3, Eq. 9–10: the NAF network of E learners
``buffer``             Algorithm 1 lines 1, 11, 26: replay buffers
``noise``              Eq. 14: Ornstein–Uhlenbeck exploration
``config``             Sec. IV's table and the choices the paper leaves open
``algorithm``          Algorithm 1 for E learners (Eq. 11–14): ``train``, the torch reference engine
``kernels``            Algorithm 1 compiled (numba): the network, its gradient, Adam, a behaviour, the greedy loop
``compiled``           the compiled engine's learners, and which engine a training runs on
``evaluation``         the greedy closed loop (Fig. 2, 7) and its metrics: the one engine
``controller``         a trained greedy policy as a file (Fig. 8)
``env``                the task as a gymnasium environment
=====================  ================================================================
"""

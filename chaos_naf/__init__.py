"""chaos_naf: model-free control of chaos with continuous deep Q-learning (Ikemoto & Ushio)."""
__version__ = "0.1.0"

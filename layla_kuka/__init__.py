"""The KUKA side, shared by the daemon, the emulator and the tools: the RSI wire codec
(:mod:`~layla_kuka.rsi`), the RSI/Ethernet configuration and reply format
(:mod:`~layla_kuka.rsi_config`), what a silent robot's last packets say
(:mod:`~layla_kuka.rsi_stop`), and the controller files LayLa exports
(:mod:`~layla_kuka.krl_export`, checked by :mod:`~layla_kuka.krl_reference`; templates in ``krl/``).

Imports nothing of LayLa's: it sits beside the model, below the daemon and the emulator.
"""

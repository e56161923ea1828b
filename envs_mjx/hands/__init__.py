"""Dual Shadow-hand tasks (SPEC 3.3, after Bi-DexHands): one agent per hand.

``hands_over``, ``hands_catch_abreast``, ``hands_catch_over2underarm``, ``hands_bottle_cap``,
``hands_pen``, ``hands_scissors``; build them with ``envs_mjx.make``. Modules: ``assets``
(the OpenAI Shadow hand from gymnasium-robotics, scene assembly), ``common`` (shared base),
``egg`` (egg + object-transfer base), one module per task.
"""

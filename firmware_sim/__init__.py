"""firmware_sim: the drive side.

Motor physics, encoder, firmware state machine, fault injection and pacing.
"""

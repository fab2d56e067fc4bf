"""companion.sim"""

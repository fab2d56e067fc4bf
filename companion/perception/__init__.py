"""companion.perception"""

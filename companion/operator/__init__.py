"""companion.operator"""

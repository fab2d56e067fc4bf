"""companion.control"""

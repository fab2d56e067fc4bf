"""companion.io"""

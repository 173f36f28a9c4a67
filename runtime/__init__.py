"""softrom.runtime"""

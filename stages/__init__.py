"""softrom.stages"""

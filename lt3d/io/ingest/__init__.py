"""Dataset adapters: conversion of a dataset's own files into lt3d's tables."""
